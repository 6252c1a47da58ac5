"""Screen benchmarks (issue 7): command sent → the page's report that it presented it, on loopback.

A real headless Chromium (Debian's `chromium`, driven by Playwright) shows the story's media on
the left screen page at 1280x720. For each command the benchmark records:

* `…presented_ms` — the page's own `latency_ms`: from the command leaving the runtime (its
  `sent_at`, taken just before the WebSocket send) to the presentation the page measured (the
  second animation frame after the change for a still; for a clip, the paint that first carries
  its start frame, or the first frame's `requestVideoFrameCallback` display time), with the
  page's clock mapped onto the session clock by NTP-style pings over the same socket;
* `…report_ms` — from just before the send to the report's arrival back in the runtime (what the
  session can know at the earliest; it includes the report's own trip back).

Goals: still image p99 ≤ 50 ms, pre-loaded clip's first frame p99 ≤ 100 ms. Baseline in the
same run: a bare WebSocket round trip to the page and back (no rendering). Commands are paced
30–80 ms apart after each report, alternating two stills / two pre-loaded clips.

The first still of a session (issue 13): a fresh page (a new browser context) connects to a fresh
screens server, as at the start of a session (nothing to restore, the screen black); the runtime
waits as a session does until the page reports the first part's still and clip loaded
(`wait_media`), then shows the still, and the session's next preloads follow
(`screens.first_still.presented`, goal p99 ≤ 50 ms, over N_FIRST pages so that the p99 is not
simply the slowest page). Its `sync_rtt_ms` (the page clock's error bound is half of it) is given
too. Raw baselines in the same run: the first still sent as soon as a fresh page has connected,
without waiting (`screens.first_still_unwaited.presented`, what sessions did before issue 13), and
the WebSocket round trip. Every line gives p50, p95, p99 and the maximum.
"""
from __future__ import annotations

import asyncio
import json
import random
from pathlib import Path
from typing import Any

import numpy as np

STORY = Path(__file__).resolve().parent.parent / "stories" / "pip-learns-to-fly" / "story.toml"
N_ECHO = 300
N_IMAGE = 200
N_CLIP = 100
N_FIRST = 80  # fresh pages for the first still after the wait
N_FIRST_UNWAITED = 30  # and for the unwaited baseline (a reference only: 10× slower, no goal)
VIEWPORT: Any = {"width": 1280, "height": 720}
GOALS_P99_MS = {"image": 50.0, "clip_first_frame": 100.0}


def _emit(name: str, samples: list[float], goal: float | None = None, **extra: Any) -> None:
    p50, p95, p99 = (round(float(p), 2) for p in np.percentile(samples, [50, 95, 99]))
    line: dict[str, Any] = {"name": name, "unit": "ms", "p50": p50, "p95": p95, "p99": p99,
                            "max": round(max(samples), 2), "n": len(samples), **extra}
    if goal is not None:
        line["goal_p99"] = goal
        line["met"] = bool(p99 <= goal)
    print(json.dumps(line), flush=True)


class _Bench:
    def __init__(self, backend: Any, events: Any) -> None:
        self.backend = backend
        self.events = events
        self.next_id = 0
        self.rng = random.Random(7)

    async def command(self, op: str, kind: str, **args: Any) -> tuple[float, float]:
        """(page-measured latency, sent → report received), both in ms."""
        self.next_id += 1
        mark = self.events.mark()
        sent = self.backend.clock.now()
        await self.backend.send("left", op, args, self.next_id)
        report = await self.events.wait_for(10, since=mark, screen="left", command_id=self.next_id, kind=kind)
        received = self.backend.clock.now()
        await asyncio.sleep(self.rng.uniform(0.03, 0.08))
        return float(report["latency_ms"]), (received - sent) * 1000.0

    async def series(self, n: int, op: str, kind: str, media: list[str],
                     **args: Any) -> tuple[list[float], list[float]]:
        presented, reported = [], []
        for i in range(n):
            if op == "clip":   # as in a session: the part's still is up, then its clip starts
                await self.command("image", "image_shown", media=media[i % 2].replace(".webm", ".png"))
            a, b = await self.command(op, kind, media=media[i % 2], **args)
            presented.append(a)
            reported.append(b)
        return presented, reported


async def _first_stills(browser: Any, clock: Any, media: Any, *, wait: bool, n: int) -> list[dict[str, Any]]:
    """The first still's report on `n` fresh pages (each a new browser context), each served by a
    fresh server: the backend remembers what a screen shows and would restore it to the next page."""
    from runtime.screens.browser import BrowserScreens, EventCollector

    still, clip = media.parts[0]
    reports = []
    for _ in range(n):
        backend = BrowserScreens(clock=clock, port=0, media=media, brightness=0.4, announce=False)
        await backend.start()
        events = EventCollector(backend).start()
        context = await browser.new_context(viewport=VIEWPORT)
        try:
            page = await context.new_page()
            await page.goto(backend.url("left"))
            await events.wait_for(30, screen="left", kind="connected")
            if wait:
                await backend.wait_media("left", [still, clip])
            await backend.send("left", "image", {"media": still}, 1)
            reports.append(await events.wait_for(30, screen="left", command_id=1, kind="image_shown"))
        finally:
            await context.close()
            events.stop()
            await backend.close()
        await asyncio.sleep(0.2)
    return reports


async def _main(chromium: str) -> None:
    from playwright.async_api import async_playwright

    from runtime.screens.browser import HEADLESS_CHROMIUM_FLAGS, BrowserScreens, EventCollector
    from runtime.core.clock import SessionClock
    from runtime.provider.story import load_story

    clock = SessionClock(asyncio.get_running_loop(), virtual=False)
    media = load_story(STORY).screen_media()
    backend = BrowserScreens(clock=clock, port=0, media=media, brightness=0.4, announce=False)
    await backend.start()
    events = EventCollector(backend).start()
    try:
        async with async_playwright() as p:
            browser = await p.chromium.launch(executable_path=chromium, args=list(HEADLESS_CHROMIUM_FLAGS))
            page = await browser.new_page(viewport=VIEWPORT)
            await page.goto(backend.url("left"))
            await events.wait_for(30, screen="left", kind="connected")
            for name in ("media/p02.png", "media/p02.webm", "media/theme.webm"):
                await backend.send("left", "preload", {"media": name}, 0)
            await page.wait_for_function("window.screenState().cached.length >= 5", timeout=30000)
            bench = _Bench(backend, events)
            echo = [await backend.echo("left") for _ in range(N_ECHO)]
            _emit("screens.ws_roundtrip_baseline", echo)
            images = await bench.series(N_IMAGE, "image", "image_shown", ["media/p01.png", "media/p02.png"])
            _emit("screens.image.presented", images[0], GOALS_P99_MS["image"])
            _emit("screens.image.report", images[1])
            clips = await bench.series(N_CLIP, "clip", "clip_started", ["media/p01.webm", "media/p02.webm"],
                                       muted=True, loop=False, sound="none", duration_s=12.0)
            _emit("screens.clip_first_frame.presented", clips[0], GOALS_P99_MS["clip_first_frame"])
            _emit("screens.clip_first_frame.report", clips[1])
            await page.close()
            unwaited = await _first_stills(browser, clock, media, wait=False, n=N_FIRST_UNWAITED)
            _emit("screens.first_still_unwaited.presented", [float(r["latency_ms"]) for r in unwaited])
            waited = await _first_stills(browser, clock, media, wait=True, n=N_FIRST)
            sync = np.percentile([float(r["sync_rtt_ms"]) for r in waited], [50, 99])
            _emit("screens.first_still.presented", [float(r["latency_ms"]) for r in waited], GOALS_P99_MS["image"],
                  sync_rtt_p50=round(float(sync[0]), 2), sync_rtt_p99=round(float(sync[1]), 2))
            _emit("screens.first_still.page_ms", [float(r["page_ms"]) for r in waited])
            await browser.close()
    finally:
        events.stop()
        await backend.close()


def run() -> None:
    from runtime.screens.browser import find_chromium

    chromium = find_chromium()
    if chromium is None:
        print(json.dumps({"name": "screens", "unit": "skipped", "value": "no chromium binary"}), flush=True)
        return
    asyncio.run(_main(chromium))


if __name__ == "__main__":
    run()
