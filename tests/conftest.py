import os
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

# The LS-DYNA deck tests load the native libraries of ansys-dyna-core and lasso-python (pandas,
# h5py and theirs). In three full runs of the suite here (2026-12-24) a later XLA compile in the
# same process then crashed with a segmentation fault (test_tool_contact, test_time_scaling, and,
# with the deck tests moved last, the deck CLI run); the deck module passes in a process of its
# own. Until the cause is found it runs in its own process (test_isolated_modules.py), and the
# suite's process does not collect it; given on the command line, it runs as usual.
ISOLATED = ("test_keyword_deck.py",)
ISOLATED_ENV = "SPG_JAX_ISOLATED_RUN"


def pytest_ignore_collect(collection_path, config):
    if collection_path.name not in ISOLATED or os.environ.get(ISOLATED_ENV):
        return None
    given = {Path(a.split("::")[0]).resolve() for a in config.args}
    return None if Path(collection_path).resolve() in given else True
