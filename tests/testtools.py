"""The external test tools (installed by ``scripts/test``) and what a test does without one.

``scripts/test`` installs each tool into ``.tools/`` or, where it cannot be had on this machine
(bpy has wheels for Python 3.11 only, npm may be absent), writes the reason to
``.tools/unavailable/NAME``. A test needing a tool calls :func:`tool`: the tool's path when
installed; a skip naming that recorded reason when the setup said it cannot be had (every such
test skips from this one line, so pytest's summary folds them into one counted line); a failure
naming the setup command when nobody ran the setup at all.
"""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT / ".tools"
SETUP = ". .venv/bin/activate && scripts/test (or SETUP_ONLY=1 scripts/test)"


def tool(name, path):
    """``path`` (under ``.tools``) if the tool ``name`` is installed; else skip or fail."""
    path = Path(path)
    if path.exists():
        return path
    marker = TOOLS / "unavailable" / name
    if marker.is_file():
        pytest.skip(f"{name} is not available on this machine: {marker.read_text().strip()} "
                    f"(recorded by scripts/test in {marker.relative_to(ROOT)})")
    pytest.fail(f"{name} is not installed: run the README's test command, {SETUP}")
