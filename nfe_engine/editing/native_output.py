"""Third-party native logs kept off the user's terminal.

mediapipe's TF-Lite and absl print INFO and WARNING lines from C++ threads straight to file descriptor 2
(and matplotlib, which it imports, warns there when HOME is read-only); Python's own settings cannot stop
them. `silenced_native_output` points descriptor 2 at a temporary file while such code runs, so that a
command's stderr holds only its own messages (`invert` on a photo with no face: one line).
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile


@contextlib.contextmanager
def silenced_native_output():
    """Descriptor 2 discarded inside the block (Python exceptions still propagate); restored after."""
    os.environ.setdefault("GLOG_minloglevel", "3")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no descriptor 2 (a service): nothing to silence
        yield
        return
    try:
        with tempfile.TemporaryFile() as sink:
            os.dup2(sink.fileno(), 2)
            try:
                yield
            finally:
                sys.stderr.flush()
                os.dup2(saved, 2)
    finally:
        os.close(saved)
