"""The live dashboard in a real browser: a HIL run served by Rerun's web viewer, opened in headless
Chromium inside a private network namespace, shows data in the paper's four panels.

The viewer and the browser run in ``unshare -n``: the page can reach nothing but the local server.
Skipped where that, or Debian's chromium, is not available.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.browser

DRIVER = Path(__file__).with_name("browser_driver.py")


def _namespaces_work() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    return subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode == 0


@pytest.fixture(scope="module")
def screenshot(tmp_path_factory):
    if shutil.which("chromium") is None:
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    if not _namespaces_work():
        pytest.skip("private network namespaces (unshare -n as root) are not permitted here")
    pytest.importorskip("websocket")
    out = tmp_path_factory.mktemp("browser") / "dashboard.png"
    r = subprocess.run(["unshare", "-n", sys.executable, str(DRIVER), str(out), "--duration", "20", "--wait", "20"],
                       capture_output=True, text=True, timeout=240, env=dict(os.environ, CI="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    info = json.loads(r.stdout.strip().splitlines()[-1])
    assert info["url"].startswith("http://127.0.0.1:")
    return out, info


def test_viewer_served_on_loopback_only(screenshot):
    _, info = screenshot
    assert "127.0.0.1" in info["url"] and "rerun%2Bhttp%3A%2F%2F127.0.0.1" in info["url"]


def test_paper_panels_show_data(screenshot):
    import matplotlib.image as mpimg

    path, _ = screenshot
    img = (mpimg.imread(path)[:, :, :3] * 255).astype(int)
    h, w, _ = img.shape
    assert w >= 1200, "the browser window is the configured 1600 px wide"
    # Coloured pixels (plot lines and their legends) in the paper's column of four panels. The
    # loading screen, or panels without data, have (almost) none.
    chromatic = (img.max(axis=2) - img.min(axis=2)) > 60
    x0, x1 = int(w * 0.14), int(w * 0.53)
    # the column of four panels spans 5 % to 74.5 % of the height (the time panel comes below it)
    bands = np.linspace(int(h * 0.05), int(h * 0.745), 5).astype(int)
    counts = [int(chromatic[a:b, x0:x1].sum()) for a, b in zip(bands[:-1], bands[1:], strict=True)]
    assert all(c > 300 for c in counts), f"coloured pixels per paper panel: {counts}"
    # Drawn series run across the panel; a legend alone holds a few dozen columns at its corner.
    spans = [float(chromatic[a:b, x0:x1].any(axis=0).mean()) for a, b in zip(bands[:-1], bands[1:], strict=True)]
    print(f"coloured pixels per paper panel {counts}, share of the panel's columns holding any {spans}")
    assert all(f > 0.5 for f in spans), f"share of each panel's width a series covers: {spans}"
    # The series colours of the blueprint are there: x (blue) over x_d (orange), which it hides
    # wherever tracking is good, so the two count together; tracking error red; d_hat green.
    region = img[:, x0:x1]

    def pixels(*colours: tuple[int, int, int]) -> int:
        return sum(int((np.abs(region - np.array(rgb)).max(axis=2) <= 30).sum()) for rgb in colours)

    for name, n in {"x and x_d": pixels((31, 119, 180), (255, 127, 14)), "x - x_d": pixels((214, 39, 40)),
                    "d_hat": pixels((44, 160, 44))}.items():
        assert n > 100, f"{name} series pixels: {n}"
