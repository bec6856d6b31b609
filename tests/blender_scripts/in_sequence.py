"""Run several of these scripts in one Blender process, one after the other, each with its own
argv: one interpreter's start instead of one per script. Each script starts from the state it
makes itself (an opened .blend, the empty home file), as it does in a fresh process.

argv: a JSON list of [script, arg, ...]. Prints ``OK`` once every script has run to its end.
"""

import json
import runpy
import sys

for script, *args in json.loads(sys.argv[1]):
    sys.argv = [script, *args]
    runpy.run_path(script, run_name="__main__")
print("OK")
