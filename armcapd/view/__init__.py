"""The live view: a small HTTP server that subscribes to the daemon's stream (:mod:`.feed`) and
serves a page drawing the arm in 3D to a browser (:mod:`.server`, ``static/``). The browser never
talks ZeroMQ: it gets a decimated stream of state snapshots as Server-Sent Events."""
