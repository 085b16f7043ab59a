"""Running, checking and (later) training policies; the ``uav-formation`` command line."""
