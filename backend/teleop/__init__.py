"""Teleop: people drive the real arena over a WebSocket; every step is recorded.

- ``protocol``: the wire format (input messages, frame header), see ``docs/teleop.md``;
- ``hub``: the web process's side: arena processes and per-client latest-frame slots;
- ``arena``: an arena process: the fixed-rate tick loop, recording, storage;
- ``ipc``: the messages between the two.

The WebSocket route is ``backend.api.routes.teleop``.
"""
