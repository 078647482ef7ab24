"""The wire: every bus message, key and QoS (protocol) and the Zenoh
sessions that carry them (bus)."""
