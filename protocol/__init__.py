"""The wire contract between agent workers, controllers and the planner service (see PROTOCOL.md)."""

PROTOCOL_VERSION = 1
