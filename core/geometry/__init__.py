"""Cameras and the strokes' start: the canonical and motion cameras (``cameras``) and Stage I's
initial strokes (``initialization``).
"""
