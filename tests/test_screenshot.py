"""report.html renders in headless Chromium (slow: starts a browser). Skipped without a Chromium binary."""

import numpy as np
import pytest
from test_experiments import TINY, TINY_BUDGET

from psirl.analysis import robustness
from psirl.analysis.screenshot import find_chromium, screenshot

pytestmark = pytest.mark.slow


@pytest.mark.skipif(find_chromium() is None, reason="no Chromium binary (Debian: apt install chromium)")
def test_report_renders_in_headless_chromium(tmp_path):
    import matplotlib.image as mpimg

    config = robustness.RobustnessConfig(setting=TINY, budget=TINY_BUDGET, methods=("sirl",), n_trials=1, size=2)
    robustness.run(config, tmp_path)
    png = screenshot(tmp_path / "report.html", tmp_path / "shot.png", width=1000, height=2400)
    image = mpimg.imread(png)[..., :3]
    assert image.shape[:2] == (2400, 1000)
    # text and tables at the top, the embedded heat maps further down: neither region is blank page
    top, middle = image[:400], image[600:1800]
    assert top.std() > 0.05
    colourful = np.abs(middle - middle.mean(axis=-1, keepdims=True)).max(axis=-1) > 0.2  # viridis, not grey
    assert colourful.mean() > 0.01, "no embedded figure visible: images did not load from data: URIs"
