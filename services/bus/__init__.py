"""The bus: Zenoh sessions, key expressions and message codecs."""
