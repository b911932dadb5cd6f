"""rnav serve: the HTTP API, the mission store, systemd notifications."""
