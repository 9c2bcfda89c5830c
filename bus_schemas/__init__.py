"""Bus key expressions, message types with their msgpack codec, and the
transport interface (Zenoh and in-process). Imports nothing of ours
(docs/design.md section 9)."""
