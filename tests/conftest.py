import pytest

from sr_mav.control.design import build_design


@pytest.fixture(scope="session")
def design():
    """The reference configuration's design (built once per test session)."""
    return build_design()
