"""The ADOS-Sim page (fig. 4.9) in a real headless Chromium, served by the real command line.

`nao-session ados-sim --serve PORT` runs as a subprocess; Playwright drives Debian's chromium
(never a downloaded browser), as in tests/test_browser_screens.py. Skips without chromium.
"""
from __future__ import annotations

import importlib.util
import re
import subprocess
from collections.abc import Iterator

import pytest

from runtime.screens.browser import HEADLESS_CHROMIUM_FLAGS, find_chromium
from tests.conftest import CLI, REPO, free_port

CHROMIUM = find_chromium()
NO_BROWSER = ("no chromium binary (apt-get install chromium)" if CHROMIUM is None else
              "no playwright package" if importlib.util.find_spec("playwright") is None else "")
pytestmark = [pytest.mark.browser, pytest.mark.skipif(bool(NO_BROWSER), reason=NO_BROWSER)]

TASKS = ["Free Play", "Calling Name", "Joint Attention", "Bubble Play", "Anticipation of Routine with Objects",
         "Responsive Social Smile", "Anticipation of a Social Routine", "Functional and Symbolic Imitation",
         "Birthday Party", "Snack Preference"]
RELEVANT = [11, 4, 7, 6, 4, 1, 7, 2, 6, 5]   # table 4.3: relevant features per task


@pytest.fixture
def page_url() -> Iterator[str]:
    port = free_port()
    proc = subprocess.Popen([*CLI, "ados-sim", "--serve", str(port), "--seed", "4"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()   # printed once the page is being served
        match = re.search(r"(http://127\.0\.0\.1:\d+/)", line)
        assert match, (line, proc.stderr.read() if proc.poll() is not None and proc.stderr else "")
        yield match.group(1)
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_the_page_simulates_shows_every_task_and_answers_a_wrong_input(page_url: str) -> None:
    from playwright.sync_api import expect, sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=list(HEADLESS_CHROMIUM_FLAGS), headless=True)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(page_url)
            # the labelled inputs of fig. 4.9
            page.get_by_label("Age").fill("4")
            page.get_by_label("Severity").fill("8")
            page.get_by_label("No words").check()
            expect(page.get_by_label("Some words")).not_to_be_checked()
            page.get_by_role("button", name="Start simulation").click()

            heading = page.get_by_role("heading", name=re.compile(r"^ADOS total score: \d+$"))
            expect(heading).to_be_visible(timeout=20_000)
            total = int(heading.inner_text().rsplit(" ", 1)[1])
            assert 17 <= total <= 19          # the illustrative table's range for 4 years, severity 8, no words
            tasks = page.locator("#tasks button")
            expect(tasks).to_have_count(10)
            assert tasks.all_inner_texts() == TASKS
            behaviours = page.locator("#behaviours li")
            for name, n in zip(TASKS, RELEVANT):
                page.get_by_role("button", name=name, exact=True).click()
                expect(page.locator("#observed-task")).to_have_text(name)
                expect(behaviours).to_have_count(n)          # one behaviour per relevant feature
                assert all(text.startswith("Child") for text in behaviours.all_inner_texts())
            assert page.locator(".feature").count() == 0     # features stay hidden from the trainee
            expect(page.locator("#sources")).to_contain_text("SYNTHETIC")
            expect(page.locator("#sources")).to_contain_text("ILLUSTRATIVE")

            # features on demand, for the trainer
            page.get_by_label("Show features (trainer)").check()
            expect(page.locator("#features tbody tr")).to_have_count(16)
            expect(page.locator(".feature")).to_have_count(RELEVANT[-1])
            expect(page.locator(".feature").first).to_have_text(re.compile(r"^EYE=[012] ⟨[xapn]{4}⟩$"))

            # simulate again: a new draw from the server (a new answer arrives and is shown)
            with page.expect_response(lambda r: r.url.endswith("/simulate") and r.status == 200) as answer:
                page.get_by_role("button", name="Simulate again").click()
            again = answer.value.json()
            expect(heading).to_have_text(f"ADOS total score: {again['total']}")
            assert [t["task"] for t in again["tasks"]] == TASKS

            # a wrong input is answered on the page, next to the form
            page.get_by_label("Age").fill("20")
            page.get_by_role("button", name="Start simulation").click()
            alert = page.get_by_role("alert")
            expect(alert).to_contain_text("age must be 2–14 years")
            expect(page.get_by_label("Age")).to_have_attribute("aria-invalid", "true")
            expect(page.locator("#result")).to_be_hidden()
            page.get_by_label("Age").fill("4")
            page.get_by_label("Severity").fill("2.5")
            page.get_by_role("button", name="Start simulation").click()
            expect(alert).to_contain_text("severity must be a whole number 1–10, not '2.5'")
            expect(page.get_by_label("Severity")).to_have_attribute("aria-invalid", "true")
            # and after a correction the page simulates again
            page.get_by_label("Severity").fill("2")
            page.get_by_label("Some words").check()
            page.get_by_role("button", name="Start simulation").click()
            expect(heading).to_be_visible()
            expect(alert).to_be_hidden()
        finally:
            browser.close()
