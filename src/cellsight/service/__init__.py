"""The cell as a running system: the vision server (HTTP API, operator page, robot socket) and its store."""
