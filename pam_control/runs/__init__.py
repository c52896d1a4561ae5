"""The run data: what the server records, read, exported and archived.

One package for the run database's files and what is made of them, in layers (import-linter's
``pam_control.runs`` contract):

- :mod:`.chunks` -- a run's samples as the database stores them: chunks of consecutive ticks,
  bit-exact both ways;
- :mod:`.schema` -- the database's schema, ``SCHEMA_VERSION`` and its ordered migrations;
- :mod:`.data` -- read-only access to the database: runs, their events and metrics, and their
  samples as a :class:`~pam_control.simulate.Trace`;
- :mod:`.export` -- a recorded run written as Parquet, MATLAB ``.mat`` or MCAP;
- :mod:`.archive` -- the lab archive: ended runs as Parquet on a folder or an object store, and
  queries over it.

The writer is the server's (``server/runs/storage.py``). Nothing is imported here: each module
is imported where it is used, so listing runs imports no numpy.
"""
