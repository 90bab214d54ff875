import pytest


@pytest.fixture(scope="session")
def variant():
    """The Mitsuba variant all forward-model tests run under (CPU, LLVM)."""
    import forward

    return forward.use_variant("llvm_ad_rgb")
