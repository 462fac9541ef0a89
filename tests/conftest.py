import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from paths import SAMPLES  # noqa: E402  (the one definition, shared with the experiments)


@pytest.fixture(scope="session")
def samples() -> Path:
    if not SAMPLES.is_dir():
        pytest.skip(f"real benchmark samples not found at {SAMPLES}")
    return SAMPLES
