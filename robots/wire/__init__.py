"""The fleet's wire contract: message models, keys, the Zenoh session and router."""
