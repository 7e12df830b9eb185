"""Shared contract of every KURL process: configuration, camera geometry, Zenoh keys, wire structs.

`import kurl_msgs` and its core modules need the standard library and numpy only, so the onboard process stays light
and the training side can use the contract without a bus. Two modules are the exceptions, each imported only by the
processes that speak that link: `bus.py` (zenoh, imported inside its function) and `mavlink.py` (pymavlink).
"""
