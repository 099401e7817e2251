"""mavatt bridge: MAVLink I/O, log formats, routing and the command line."""
