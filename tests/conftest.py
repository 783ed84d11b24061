from mpi4py import MPI

import pytest


def pytest_collection_modifyitems(config, items):
    size = MPI.COMM_WORLD.size
    skip_parallel = pytest.mark.skip(reason="serial only (skip_in_parallel)")
    skip_serial = pytest.mark.skip(reason="needs more than one rank (mpi_only)")
    for item in items:
        if size > 1 and item.get_closest_marker("skip_in_parallel"):
            item.add_marker(skip_parallel)
        if size == 1 and item.get_closest_marker("mpi_only"):
            item.add_marker(skip_serial)


@pytest.fixture
def comm():
    return MPI.COMM_WORLD
