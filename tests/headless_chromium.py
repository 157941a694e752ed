"""Headless Chromium through Playwright, for the browser tests, the benchmarks and the README's screenshots.

WebGL is drawn by SwiftShader on the CPU (no GPU here): a frame of the kitchen takes 0.3-0.5 s, which a
browser with a GPU draws in milliseconds.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def close_webgl_notice(page) -> None:
    """Close viser's notice that WebGL runs in software (this Chromium's, not a user's) and wait until it is gone."""
    notice = page.get_by_text("Software WebGL rendering detected")
    try:
        notice.first.wait_for(timeout=5_000)
    except Exception:  # noqa: BLE001 - a Playwright TimeoutError: the page did not show it
        return
    page.evaluate(_CLOSE_WEBGL_NOTICE)
    notice.first.wait_for(state="detached", timeout=5_000)


_CLOSE_WEBGL_NOTICE = """() => {
  let box = null;
  for (const el of document.querySelectorAll('div'))
    if (el.textContent.trim().startsWith('Software WebGL rendering detected') && el.querySelector('button')) box = el;
  if (box) box.querySelector('button').click();
}"""


def has_chromium() -> bool:
    """Whether :data:`CHROMIUM` and Playwright are installed (``scripts/setup.sh --test`` installs both)."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return False
    return os.path.exists(CHROMIUM)


@contextmanager
def chromium() -> Iterator:
    """A headless Chromium (a Playwright ``Browser``), closed when the block ends."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield browser
        finally:
            browser.close()
