"""Telemetry plane over Zenoh: one session factory, one topic table, typed payloads, non-blocking
publishers, request/reply helpers and a fake stack. See docs/telemetry.md."""
