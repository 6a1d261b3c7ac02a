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
