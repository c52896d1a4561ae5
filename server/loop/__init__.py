"""The live loop: its core (:mod:`~server.loop.core`, the one ``execute`` of every command), the
loop's own process and the web side's port to it, the shared-memory ring, the fan-out hub."""
