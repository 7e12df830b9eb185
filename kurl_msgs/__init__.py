"""Shared contract of every KURL process: configuration, camera geometry, Zenoh keys, wire structs.

Depends on the standard library and numpy only, so the onboard process stays light.
"""
