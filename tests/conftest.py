import gc
import os

import jax
import pytest

jax.config.update("jax_enable_x64", True)
# the suite compiles afresh (``spg-jax`` commands called in-process would otherwise keep their
# programs in the user's cache); tests of the cache give their own directory
os.environ["SPG_JAX_CACHE_DIR"] = "off"


def _memory_maps():
    """(memory mappings of this process, the kernel's limit per process); (0, 0) where /proc
    does not tell."""
    try:
        with open("/proc/self/maps") as f:
            count = sum(1 for _ in f)
        with open("/proc/sys/vm/max_map_count") as f:
            return count, int(f.read())
    except (OSError, ValueError):
        return 0, 0


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after a test module once the process holds half of the
    memory mappings Linux allows it.

    Every loaded XLA:CPU executable holds mappings of its own (setting up and running the small
    `conduction` scene adds about 1,200), and JAX keeps them while its caches do. Over the whole
    suite one process passed the limit (vm.max_map_count, 65,530 here), and the next compile died
    with a segmentation fault, at whichever test came next as the suite grew (test_tool_contact,
    test_time_scaling, the deck tests, test_thermal). jax.clear_caches() returns a process to
    its mappings after import; clearing only past half the limit keeps the recompilation it
    causes to a few modules."""
    yield
    count, limit = _memory_maps()
    if limit and count > limit // 2:
        jax.clear_caches()
        gc.collect()
