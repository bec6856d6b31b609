"""``python -m doodle4d.core.worker``: the worker process (see ``service``)."""

import sys

from .service import main

sys.exit(main())
