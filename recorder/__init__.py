"""MCAP recording, replay and reports of powerbeam sessions (docs/protocol.md keys, recorded as-is)."""
