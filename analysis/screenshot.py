"""Render a report page in headless Chromium and save a screenshot (a check that report.html renders offline).

``python -m psirl.analysis.screenshot results/compare/report.html shot.png`` — needs a Chromium binary (Debian's
``chromium`` package). Chromium runs with ``--headless --no-sandbox --disable-gpu
--disable-background-networking`` and a fresh ``--user-data-dir`` that is removed afterwards, so nothing is
fetched and no profile state leaks between runs.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tempfile
from pathlib import Path

#: Binaries tried, in order, when none is given.
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")


def find_chromium() -> str | None:
    """The first Chromium binary on PATH, or ``None``."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def screenshot(page, png, *, width: int = 1280, height: int = 3000, chromium: str | None = None, timeout: float = 120):
    """Screenshot ``page`` (an HTML file) into ``png``; returns the PNG's path. Raises ``FileNotFoundError``
    without a Chromium binary and ``RuntimeError`` when Chromium fails or writes no image."""
    page, png = Path(page).resolve(), Path(png).resolve()
    if not page.is_file():
        raise FileNotFoundError(f"no page {page}")
    binary = chromium or find_chromium()
    if binary is None:
        raise FileNotFoundError(f"no Chromium binary found (tried {', '.join(CHROMIUM_NAMES)})")
    png.parent.mkdir(parents=True, exist_ok=True)
    png.unlink(missing_ok=True)
    with tempfile.TemporaryDirectory(prefix="psirl-chromium-") as profile:
        command = [
            binary,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            f"--user-data-dir={profile}",
            "--hide-scrollbars",
            f"--window-size={int(width)},{int(height)}",
            f"--screenshot={png}",
            page.as_uri(),
        ]
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout, check=False)
    if done.returncode != 0 or not png.is_file():
        raise RuntimeError(f"chromium failed (exit {done.returncode}): {done.stderr.strip()[-500:]}")
    return png


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("page", type=Path)
    parser.add_argument("png", type=Path)
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=3000)
    args = parser.parse_args(argv)
    print(screenshot(args.page, args.png, width=args.width, height=args.height))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
