"""Fixtures shared by the scene tests."""
import pytest


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A fresh scene cache directory per test module (``GDGEN_CACHE``), so generated scenes never
    touch the user's cache."""
    with pytest.MonkeyPatch.context() as mp:
        d = tmp_path_factory.mktemp("gdgen_cache")
        mp.setenv("GDGEN_CACHE", str(d))
        yield d
