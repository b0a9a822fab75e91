import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


@pytest.fixture
def port():
    from tests.helpers import free_port  # not at the top: tests.helpers imports torch, which unit tests may not need

    return free_port()
