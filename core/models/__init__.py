"""Models and devices: the one loader for hub ids, folders and single files (``loading``), the hub's
quiet mode (``hub``), downloads with progress (``download``), and devices and dtypes (``devices``).
"""
