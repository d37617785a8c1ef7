"""What crosses a process boundary: the endpoints (endpoints: where the sockets are) and
the telemetry wire format and its subscriber (telemetry). The command client is rtctl.client.
Light: nothing here imports numba."""
