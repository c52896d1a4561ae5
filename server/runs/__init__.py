"""The run storage: the recorder writing SQLite in the loop process, and what the run, model and
identification routes share (the runs context)."""
