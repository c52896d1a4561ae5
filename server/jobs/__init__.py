"""Jobs the server runs beside the loop: the identification run and the tune (its own process).
They talk to the loop through its port (:mod:`server.port`) and store through :mod:`server.runs`."""
