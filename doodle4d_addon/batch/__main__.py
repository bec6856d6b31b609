"""``python -m doodle4d.batch ARGS``, or this file run by its path (``blender -b --python
doodle4d_addon/batch/__main__.py -- ARGS``, ``python doodle4d_addon/batch/__main__.py ARGS``)."""

from __future__ import annotations

import sys

if not __package__:
    # Run as a file: import the package this file belongs to from where it lies (the extension's
    # folder, or the repository's folders laid out as the zip lays them out), then run its batch.
    import importlib.util
    from pathlib import Path

    _here = Path(__file__).resolve().parent.parent  # the package's folder: batch/ lies in it
    _rooms = [_here] if (_here / "core").is_dir() else [_here, _here.parent]
    _spec = importlib.util.spec_from_file_location(
        "doodle4d", _here / "__init__.py", submodule_search_locations=[str(p) for p in _rooms]
    )
    assert _spec is not None and _spec.loader is not None  # a file location always has both
    sys.modules["doodle4d"] = _package = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_package)
    from doodle4d.batch import main
else:
    from . import main

if __name__ == "__main__":
    sys.exit(main())
