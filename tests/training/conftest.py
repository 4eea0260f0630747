import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    """The machine is shared by several engineers: two OpenMP threads on an oversubscribed pair of
    cores spin on each other (10x slower); one thread per test process avoids it.  Session scope so
    that module-scoped fixtures (the staged pipeline) run under it too."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
