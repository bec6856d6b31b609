"""The optimisation: the shared loop with progress, cancel and resume (``loop``), Stage I
(``stage1``, with ``reseed``), Stage II (``stage2``), and both stages run together (``pipeline``).
"""
