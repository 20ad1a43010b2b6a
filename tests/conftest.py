"""Session-wide test settings."""

import pytest


@pytest.fixture(autouse=True)
def _private_realisation_cache(tmp_path_factory, monkeypatch):
    """Controllers designed in a test (and in the CLI processes it starts) are cached
    in a folder of the test session, never in the user's ~/.cache."""
    monkeypatch.setenv("PSERVO_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "realisations"))
