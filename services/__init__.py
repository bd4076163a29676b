"""coaegis services: thin Zenoh shells around the pure cores in each package."""
