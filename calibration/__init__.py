"""Pure calibration computation: arrays and dataclasses in, dataclasses out.

Nothing in this package touches files, the network, clocks or a camera SDK, so every stage can
be tested on synthetic arrays (see ``tests/test_architecture.py``).
"""
