"""Publishing poses over ZeroMQ (msgpack), the control socket, and the client."""
