"""A real headless browser for the view tests: Debian's chromium driven by selenium.

Nothing is downloaded at run time: the browser is /usr/bin/chromium and the driver
/usr/bin/chromedriver (``apt-get install -y chromium chromium-driver``). Missing ones fail the
test with that line (never a skip).
"""

from __future__ import annotations

import io
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
APT_LINE = "apt-get update && apt-get install -y chromium chromium-driver"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader", "--window-size=1400,900")


def require_chromium() -> None:
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not Path(p).is_file()]
    if missing:
        pytest.fail(f"the browser test needs {', '.join(missing)}: install them with `{APT_LINE}`", pytrace=False)
    try:
        import selenium  # noqa: F401
    except ImportError:
        pytest.fail("the browser test needs selenium: pip install selenium", pytrace=False)


class Browser:
    """One headless chromium with a fresh profile; console messages kept."""

    def __init__(self):
        require_chromium()
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        self.profile = tempfile.mkdtemp(prefix="om_chromium_")
        opts = webdriver.ChromeOptions()
        opts.binary_location = CHROMIUM
        for f in FLAGS:
            opts.add_argument(f)
        opts.add_argument(f"--user-data-dir={self.profile}")
        opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
        self.driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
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


# colour classes of tools.view_scene's palette (shaded: checked by dominance, not equality)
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
