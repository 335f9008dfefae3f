"""Test-suite settings.

``RHINOUS_DEBUG=1``: the ``rhinous`` command line (:func:`fusion.cli.main`, also in the
subprocesses a test starts) lets an unexpected exception propagate with its traceback instead
of folding it into one line, so a test never passes over a programming error. Tests of the
one-line behaviour unset it explicitly.
"""

import os

os.environ["RHINOUS_DEBUG"] = "1"
