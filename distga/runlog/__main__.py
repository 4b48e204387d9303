"""``python -m distga.runlog RFD WFD [STOPFD]``: the run log's writer process (see
``service`` and ``child``)."""

import os
import sys

from .child import serve

code = serve(*(int(fd) for fd in sys.argv[1:4]))
sys.stderr.flush()
os._exit(code)  # the file is closed: skip the interpreter's slow teardown
