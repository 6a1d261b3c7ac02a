from __future__ import annotations

from grainctl.events import EventBus


async def test_subscribers_get_events_in_order() -> None:
    bus = EventBus()
    async with bus.subscribe() as a, bus.subscribe() as b:
        assert bus.subscribers == 2
        bus.publish("state", {"state": "running"})
        bus.publish("step", {"index": 0})
        for sub in (a, b):
            first, second = await sub.get(1.0), await sub.get(1.0)
            assert first is not None and second is not None
            assert (first.kind, second.kind) == ("state", "step")
            assert second.id == first.id + 1
    assert bus.subscribers == 0


async def test_a_slow_subscriber_loses_its_oldest_events_not_the_publishers_time() -> None:
    bus = EventBus(maxsize=4)
    async with bus.subscribe() as slow:
        for i in range(10):
            bus.publish("step", {"index": i})
        assert slow.dropped == 6
        got = [await slow.get(0.1) for _ in range(4)]
        assert [e.data["index"] for e in got if e] == [6, 7, 8, 9]
        assert await slow.get(0.05) is None


async def test_a_subscriber_naming_its_last_event_gets_the_kept_ones_after_it() -> None:
    bus = EventBus(keep=3)
    for i in range(5):
        bus.publish("step", {"i": i})  # ids 1-5; 3, 4 and 5 kept
    async with bus.subscribe(after=3) as sub:
        got = [await sub.get(timeout=0.0) for _ in range(2)]
        assert [e.id for e in got if e is not None] == [4, 5] and not sub.lost
        assert await sub.get(timeout=0.0) is None
    async with bus.subscribe(after=1) as sub:  # 2 is no longer kept
        assert sub.lost and (await sub.get(timeout=0.0)).id == 3  # type: ignore[union-attr]
    async with bus.subscribe(after=99) as sub:  # ids of an earlier process
        assert sub.lost
    async with bus.subscribe() as sub:
        assert not sub.lost and await sub.get(timeout=0.0) is None
