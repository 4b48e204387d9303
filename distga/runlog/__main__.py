"""``python -m distga.runlog RFD WFD``: the run log's writer process (see ``service``)."""

import os
import sys

from .service import _serve

code = _serve(int(sys.argv[1]), int(sys.argv[2]))
sys.stderr.flush()
os._exit(code)  # the file is closed: skip the interpreter's slow teardown
