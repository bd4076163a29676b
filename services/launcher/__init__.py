"""Local launcher: the whole cluster as processes on one machine over Zenoh peers."""
