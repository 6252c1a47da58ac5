"""`runtime.core.concurrency`: run_together keeps asyncio.gather's promises (concurrent, the first
failure propagates at once and cancels the rest, a cancelled caller waits for every command to
unwind), run_then calls back from the command's own last step, and the session clock's alarm
rings on time.
All on the virtual-time loop, where "at once" and "concurrent" are exact instants."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any

import pytest

from runtime.core.clock import SessionClock, run_with_clock
from runtime.core.concurrency import Mailbox, run_then, run_together


def virtual(main: Callable[[], Awaitable[Any]]) -> Any:
    return run_with_clock(main, virtual=True)


async def _step(log: list[tuple[str, float]], name: str, seconds: float, fail: bool = False) -> str:
    loop = asyncio.get_running_loop()
    try:
        await asyncio.sleep(seconds)
    except asyncio.CancelledError:
        log.append((f"{name} cancelled", loop.time()))
        raise
    if fail:
        log.append((f"{name} failed", loop.time()))
        raise RuntimeError(name)
    log.append((f"{name} done", loop.time()))
    return name


@pytest.mark.parametrize("n", [1, 2, 5])
def test_commands_run_at_the_same_time_and_return_when_all_are_done(n: int) -> None:
    log: list[tuple[str, float]] = []

    async def main() -> float:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await run_together([_step(log, f"c{i}", 1.0 + i) for i in range(n)])
        return loop.time() - t0

    assert virtual(main) == pytest.approx(float(n))  # the longest, not the sum
    assert sorted(log) == sorted((f"c{i} done", pytest.approx(1.0 + i)) for i in range(n))


def test_nothing_to_run_returns_at_once() -> None:
    async def main() -> float:
        await run_together([])
        return asyncio.get_running_loop().time()

    assert virtual(main) == 0.0


@pytest.mark.parametrize("failing", [0, 1, 2], ids=["the-callers-own", "a-task", "the-last-task"])
def test_the_first_failure_propagates_at_once_and_cancels_the_others(failing: int) -> None:
    log: list[tuple[str, float]] = []

    async def main() -> tuple[str, float]:
        loop = asyncio.get_running_loop()
        commands = [_step(log, f"c{i}", 5.0, fail=False) for i in range(3)]
        commands[failing].close()
        commands[failing] = _step(log, f"c{failing}", 1.0, fail=True)
        try:
            await run_together(commands)
        except RuntimeError as exc:
            caught = (str(exc), loop.time())
        await asyncio.sleep(10)  # the caller itself is not left cancelled
        return caught

    assert virtual(main) == (f"c{failing}", 1.0)
    others = {f"c{i}" for i in range(3)} - {f"c{failing}"}
    assert (f"c{failing} failed", 1.0) in log
    assert {name.split()[0] for name, _ in log if name.endswith("cancelled")} == others
    assert not [name for name, _ in log if name.endswith("done")]


def test_a_command_that_never_started_is_closed_not_left_unawaited() -> None:
    """The first command fails at its first step: the others' tasks are cancelled before they
    ran, so their commands never start (nothing is sent) and are closed, without Python's
    "coroutine … was never awaited" warning at their collection."""
    import gc
    import inspect
    import warnings

    started: list[str] = []

    async def refused() -> None:
        raise RuntimeError("refused at once")

    async def command(name: str) -> None:
        started.append(name)
        await asyncio.sleep(1.0)

    async def main() -> list[Any]:
        others = [command("a"), command("b")]
        with pytest.raises(RuntimeError, match="refused at once"):
            await run_together([refused(), *others])
        await asyncio.sleep(0.5)  # the cancelled tasks have run their (only) step
        return others

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        others = virtual(main)
        gc.collect()
    assert started == []
    assert [inspect.getcoroutinestate(c) for c in others] == [inspect.CORO_CLOSED] * 2
    assert not [w for w in seen if "never awaited" in str(w.message)], [str(w.message) for w in seen]


def test_a_cancelled_caller_waits_until_every_command_has_unwound() -> None:
    log: list[tuple[str, float]] = []

    async def caller() -> None:
        try:
            await run_together([_step(log, f"c{i}", 5.0) for i in range(3)])
        finally:
            log.append(("caller unwinding", asyncio.get_running_loop().time()))

    async def main() -> None:
        task = asyncio.create_task(caller())
        await asyncio.sleep(2.0)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    virtual(main)
    assert log[-1] == ("caller unwinding", 2.0)
    assert sorted(name for name, _ in log[:-1]) == ["c0 cancelled", "c1 cancelled", "c2 cancelled"]


def test_a_failure_and_an_outside_cancellation_together_end_as_a_cancellation() -> None:
    """The caller is cancelled from outside just before a command's failure reaches it: the
    outside cancellation must not be taken back (a pause, a stop must go on)."""
    caller_task: list[asyncio.Task[None]] = []

    async def failing() -> None:
        await asyncio.sleep(1.0)
        asyncio.get_running_loop().call_soon(caller_task[0].cancel)  # queued before the failure's callback
        raise RuntimeError("c1")

    async def caller() -> None:
        await run_together([asyncio.sleep(5.0), failing()])

    async def main() -> None:
        task = asyncio.create_task(caller())
        caller_task.append(task)
        with pytest.raises(asyncio.CancelledError):
            await task
        assert task.cancelled()

    virtual(main)


def test_a_failure_seen_after_the_caller_left_does_not_cancel_it_later() -> None:
    """Two commands end in the same loop pass, the second failing: the caller sees the failure
    when it awaits that command; the failure's own callback, still queued, must not cancel the
    caller's next await."""
    log: list[tuple[str, float]] = []

    async def main() -> float:
        loop = asyncio.get_running_loop()
        with pytest.raises(RuntimeError):
            await run_together([_step(log, "c0", 1.0), _step(log, "c1", 1.0), _step(log, "c2", 1.0, fail=True)])
        await asyncio.sleep(3.0)
        return loop.time()

    assert virtual(main) == 4.0


def test_a_command_failing_while_it_unwinds_after_the_caller_left_leaves_the_caller_alone() -> None:
    """The first command fails; a second one takes a while to unwind from its cancellation and
    fails then (a robot answering its stop late). The caller has already left with the first
    failure: the late one must not cancel whatever it does next."""

    async def fails_soon() -> None:
        await asyncio.sleep(0.5)
        raise RuntimeError("first")

    async def unwinds_slowly() -> None:
        try:
            await asyncio.sleep(10.0)
        except asyncio.CancelledError:
            await asyncio.sleep(1.0)
            raise RuntimeError("late") from None

    async def main() -> float:
        loop = asyncio.get_running_loop()
        with pytest.raises(RuntimeError, match="first"):
            await run_together([fails_soon(), unwinds_slowly()])
        await asyncio.sleep(3.0)  # the late failure comes at 1.5 s, during this sleep
        return loop.time()

    assert virtual(main) == 3.5


def test_two_failures_at_the_same_instant_raise_the_first_not_a_cancellation() -> None:
    """The second failure must not cancel the caller a second time (it would then look cancelled
    from outside and end as CancelledError)."""

    async def main() -> str:
        log: list[tuple[str, float]] = []
        try:
            await run_together(
                [_step(log, "c0", 5.0), _step(log, "c1", 1.0, fail=True), _step(log, "c2", 1.0, fail=True)]
            )
        except RuntimeError as exc:
            await asyncio.sleep(1.0)  # and the caller is not left cancelled
            return str(exc)
        return "no failure"

    assert virtual(main) == "c1"


def test_the_mailbox_hands_items_over_in_order_and_wakes_its_waiting_reader() -> None:
    async def main() -> list[Any]:
        loop = asyncio.get_running_loop()
        box: Mailbox[int] = Mailbox()
        box.put(1)
        box.put(2)
        got = [await box.get(), await box.get()]  # ready items: no waiting
        loop.call_later(2.0, box.put, 3)
        got.append(await box.get())  # waits until the put
        got.append(loop.time())
        loop.call_later(1.0, box.put, 4)
        got.append(await box.get())  # and waits again: the reader is not left registered
        got.append(loop.time())
        return got

    assert virtual(main) == [1, 2, 3, 2.0, 4, 3.0]


def test_the_mailbox_has_one_reader() -> None:
    async def main() -> str:
        box: Mailbox[int] = Mailbox()
        first = asyncio.create_task(box.get())
        await asyncio.sleep(0)
        try:
            await box.get()
        except RuntimeError as exc:
            first.cancel()
            return str(exc)
        return "no error"

    assert virtual(main) == "a Mailbox has one reader: another get() is already waiting"


def test_run_then_calls_back_from_the_last_step_however_the_command_ended() -> None:
    """The callback runs before the task is seen done by anyone else, on success, failure and
    cancellation alike."""

    async def main() -> list[Any]:
        loop = asyncio.get_running_loop()
        seen: list[Any] = []

        async def ok() -> None:
            await asyncio.sleep(1.0)

        async def broken() -> None:
            await asyncio.sleep(1.0)
            raise RuntimeError("broken")

        for command in (ok(), broken(), asyncio.sleep(5.0)):
            task = loop.create_task(run_then(command, lambda: seen.append((loop.time(), asyncio.current_task()))))
            if command.__qualname__ == "sleep":
                await asyncio.sleep(0.5)
                task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            assert seen[-1][1] is task  # called from inside the task's own step
        return [round(t, 6) for t, _ in seen]

    assert virtual(main) == [1.0, 2.0, 2.5]


def test_the_alarm_rings_at_its_session_time_and_a_cancelled_one_never_does() -> None:
    async def main() -> list[Any]:
        loop = asyncio.get_running_loop()
        clock = SessionClock(loop, virtual=True)
        rung = clock.alarm(2.5)
        silenced = clock.alarm(1.0)
        past = clock.alarm(-1.0)
        silenced.cancel()
        await rung.rung
        return [clock.now(), silenced.rung.cancelled(), past.rung.done() and not past.rung.cancelled()]

    assert virtual(main) == [2.5, True, True]


def test_on_the_real_clock_the_alarm_rings_no_earlier_than_its_time() -> None:
    async def main() -> float:
        clock = SessionClock(asyncio.get_running_loop(), virtual=False)
        target = clock.now() + 0.12  # long enough for the two-stage arming
        await clock.alarm(target).rung
        return clock.now() - target

    assert run_with_clock(main, virtual=False) >= 0.0
