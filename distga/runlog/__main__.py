"""``python -m distga.runlog RFD WFD [STOPFD]``: the run log's writer process (see
``service``)."""

import os
import sys

from .service import _serve

code = _serve(*(int(fd) for fd in sys.argv[1:4]))
sys.stderr.flush()
os._exit(code)  # the file is closed: skip the interpreter's slow teardown
