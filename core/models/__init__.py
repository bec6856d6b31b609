"""Models and devices: the one loader for hub ids, folders and single files (``loading``), the hub's
quiet mode (``hub``), downloads with progress (``download``), devices and dtypes (``devices``), and
the models a job keeps for the next (``cache``).
"""
