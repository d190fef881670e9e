"""A real headless browser for the view tests: Debian's chromium driven by selenium.

Nothing is downloaded at run time: the browser is Debian's chromium and its driver chromedriver
(``apt-get install -y chromium chromium-driver``), found on PATH (or at OM_CHROMIUM /
OM_CHROMEDRIVER). Where one is missing the test is skipped with that install line; with
OM_REQUIRE_BROWSER=1 (as .ci/run sets) it fails with the same text instead.
"""

from __future__ import annotations

import io
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

APT_LINE = "apt-get install chromium chromium-driver"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader", "--window-size=1400,900")


def _find(env: str, name: str) -> str:
    """The executable named by the environment variable ``env``, else ``name`` on PATH ("" if none)."""
    path = os.environ.get(env)
    if path is not None:
        return path if Path(path).is_file() and os.access(path, os.X_OK) else ""
    return shutil.which(name) or ""


def browser_missing() -> str:
    """Why the browser test cannot run here ("" when chromium, chromedriver and selenium are all present)."""
    missing = [name for env, name in (("OM_CHROMIUM", "chromium"), ("OM_CHROMEDRIVER", "chromedriver"))
               if not _find(env, name)]
    if missing:
        return f"the browser test needs {' and '.join(missing)}, missing here: install with `{APT_LINE}`"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "the browser test needs selenium: pip install selenium"
    return ""


def require_chromium() -> None:
    """Skip the calling test when the browser is missing, or fail it when OM_REQUIRE_BROWSER=1."""
    reason = browser_missing()
    if not reason:
        return
    if os.environ.get("OM_REQUIRE_BROWSER") == "1":
        pytest.fail(reason + " (OM_REQUIRE_BROWSER=1)", pytrace=False)
    pytest.skip(reason)


class Browser:
    """One headless chromium with a fresh profile; console messages kept."""

    def __init__(self):
        require_chromium()
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        self.profile = tempfile.mkdtemp(prefix="om_chromium_")
        opts = webdriver.ChromeOptions()
        opts.binary_location = _find("OM_CHROMIUM", "chromium")
        for f in FLAGS:
            opts.add_argument(f)
        opts.add_argument(f"--user-data-dir={self.profile}")
        opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
        self.driver = webdriver.Chrome(service=Service(_find("OM_CHROMEDRIVER", "chromedriver")), options=opts)
        self.console = []

    def get(self, url: str) -> None:
        self.driver.get(url)

    def logs(self) -> list:
        self.console += self.driver.get_log("browser")
        return self.console

    def errors(self) -> list:
        return [e for e in self.logs() if e.get("level") == "SEVERE"]

    def canvas(self) -> np.ndarray:
        """The 3D canvas as an RGB uint8 array (element screenshot)."""
        from PIL import Image
        from selenium.webdriver.common.by import By

        el = self.driver.find_element(By.TAG_NAME, "canvas")
        return np.asarray(Image.open(io.BytesIO(el.screenshot_as_png)).convert("RGB"))

    def wait_for(self, cond, timeout=60.0, what="condition"):
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            last = cond()
            if last is not None and last is not False:
                return last
            time.sleep(0.2)     # polling the page; the condition is what we wait on
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def close(self) -> None:
        try:
            self.driver.quit()
        finally:
            shutil.rmtree(self.profile, ignore_errors=True)


def save_png(path: Path, img: np.ndarray) -> Path:
    from PIL import Image

    Image.fromarray(img).save(path)
    return path


# colour classes of view.scene's palette (shaded: checked by dominance, not equality)
def blue_mask(img):
    r, g, b = (img[..., k].astype(int) for k in range(3))
    return (b > 110) & (b > r + 60) & (b > g + 40)


def green_mask(img):
    r, g, b = (img[..., k].astype(int) for k in range(3))
    return (g > 100) & (g > r + 50) & (g > b + 40)


def red_mask(img):
    r, g, b = (img[..., k].astype(int) for k in range(3))
    return (r > 120) & (r > g + 60) & (r > b + 60)


def dilate(mask, k=4):
    out = mask.copy()
    for dy in range(-k, k + 1):
        for dx in range(-k, k + 1):
            out |= np.roll(np.roll(mask, dy, 0), dx, 1)
    return out
