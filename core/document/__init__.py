"""The sketch document and its formats: the JSON document (``sketch``), the batch's files (``exports``:
SVG, GIF, views) and the interchange formats (``interchange``: animated glTF, USD curves).
"""
