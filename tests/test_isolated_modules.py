"""The test modules that run in a process of their own (conftest.ISOLATED), with the suite's
marker selection: their native libraries stay out of the suite's process."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ISOLATED, ISOLATED_ENV

HERE = Path(__file__).resolve().parent


@pytest.mark.parametrize("module", ISOLATED)
def test_module_passes_in_its_own_process(module, request):
    marks = request.config.option.markexpr or "not slow"
    env = dict(os.environ, **{ISOLATED_ENV: "1"})
    run = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-m", marks, str(HERE / module)],
                         env=env, capture_output=True, text=True, cwd=HERE.parent)
    assert run.returncode == 0, (run.stdout[-4000:] + run.stderr[-4000:])
