"""Settings and their serialisation: every setting declared once (``settings``, ``requests``), read
and written as JSON-ready dicts (``fields``), read back from a document (``recorded``), and the
estimate of a run's time and memory (``estimate``). Standard library only: Blender imports it.
"""
