import jax

jax.config.update("jax_enable_x64", True)

# The LS-DYNA deck tests load the native libraries of ansys-dyna-core and lasso-python (pandas,
# h5py and theirs) into the test process. In two full runs of the suite here (2026-12-24) a
# later XLA compile then crashed with a segmentation fault (in test_tool_contact and in
# test_time_scaling, each passing on its own and after the deck tests alone): until the cause
# is found, the deck tests run last, so that no other test compiles after those libraries load.
LAST = ("test_keyword_deck.py",)


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: item.path.name in LAST)  # stable: the order is kept otherwise
