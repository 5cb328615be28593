"""The service: command line, and (later) the REST API, job worker and store, composed from
``cameras`` and ``calibration``."""
