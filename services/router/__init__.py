"""The Zenoh router of a multi-machine cluster (`coaegis router`) and the secure profile's
credentials (`coaegis certs`). See docs/deploy.md."""
