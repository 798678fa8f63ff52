"""The wire protocol: the key space (keys.py) and the one message codec (codec.py)."""
