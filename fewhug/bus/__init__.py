"""The wire protocol: the channels table (channels.py), the key space built from it (keys.py) and the one message
codec (codec.py)."""
