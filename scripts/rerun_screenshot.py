"""Screenshot of the rerun web viewer showing a session recording (for docs/rerun.md).

    .venv/bin/rerun LOG.rrd --web-viewer --web-viewer-port 9095 --port 9896 --renderer webgl &
    .venv/bin/python scripts/rerun_screenshot.py docs/img/rerun-session.png [--at 0.42]

Headless Chromium (system `chromium`, WebGL through SwiftShader) via Playwright: load the
viewer, let it ingest the recording, click the time bar at fraction `--at` of the session so
the screens show a picture, and save a 1600×1000 screenshot.
"""
from __future__ import annotations

import argparse
import asyncio
import shutil
from pathlib import Path

VIEWER = "http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A{grpc}%2Fproxy&renderer=webgl"
SIZE = {"width": 1600, "height": 1000}
TIME_BAR = (317, 1394, 985)  # x from, x to, y of the time bar in a 1600×1000 viewer with the default blueprint


async def shoot(out: Path, web: int, grpc: int, at: float, settle_s: float) -> None:
    from playwright.async_api import async_playwright

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    async with async_playwright() as p:
        browser = await p.chromium.launch(executable_path=chromium, headless=True, args=[
            "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"])
        page = await browser.new_page(viewport=SIZE)
        await page.goto(VIEWER.format(web=web, grpc=grpc))
        await page.wait_for_timeout(settle_s * 1000)
        x0, x1, y = TIME_BAR
        await page.mouse.click(x0 + at * (x1 - x0), y)
        await page.wait_for_timeout(10_000)
        out.parent.mkdir(parents=True, exist_ok=True)
        await page.screenshot(path=str(out), timeout=180_000, animations="disabled")
        await browser.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--web", type=int, default=9095)
    parser.add_argument("--grpc", type=int, default=9896)
    parser.add_argument("--at", type=float, default=0.42, help="where to put the time cursor (0-1)")
    parser.add_argument("--settle", type=float, default=60.0, help="seconds to let the viewer load")
    args = parser.parse_args()
    asyncio.run(shoot(args.out, args.web, args.grpc, args.at, args.settle))


if __name__ == "__main__":
    main()
