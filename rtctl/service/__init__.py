"""``rtctl serve``: the daemon (daemon), its command and telemetry servers (server), the
command semantics against an Engine (commands) and systemd notification (sdnotify)."""
