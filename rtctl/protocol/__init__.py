"""What crosses a process boundary: every wire code (codes: the version, modes, trips,
driver status, the flags word, the telemetry columns), the one codec of both channels
(codec: msgpack settings, the version check, a builder for every body), the telemetry
batches and their subscriber (telemetry), and the endpoints (endpoints: where the sockets
are). The command client is rtctl.client. docs/protocol.md is the contract these
implement. Light: nothing here but telemetry imports numpy, and nothing imports numba."""
