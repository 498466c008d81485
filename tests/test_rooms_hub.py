"""The room hub on its own: queues (drop-oldest, counters), presence, fan-out, dead sockets, voice activity."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from mouthpiece.errors import InputError
from mouthpiece.rooms.hub import Hub, ParticipantInfo, ReceiverQueue, RoomFullError, VoiceActivity, pump
from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb

JOINED, LEFT, UPDATED = pb.Presence.EVENT_JOINED, pb.Presence.EVENT_LEFT, pb.Presence.EVENT_UPDATED


def run(coro):
    return asyncio.run(coro)


def info(pid: int, name: str | None = None, role: int = pb.ROLE_STUDENT) -> ParticipantInfo:
    return ParticipantInfo(id=pid, display_name=name or f"p{pid}", role=role, model_id="m",
                           faps=codec.default_fap_format().to_pb())


def drain(member) -> list[pb.ServerMessage]:
    out = []
    while (data := member.queue.get_nowait()) is not None:
        out.append(codec.decode_server_message(data))
    return out


def cases(messages) -> list[str]:
    return [m.WhichOneof("message") for m in messages]


# ── ReceiverQueue ──

def test_media_queue_drops_oldest_and_counts():
    async def main():
        q = ReceiverQueue(media_limit=3, control_limit=4)
        results = [q.put_media(bytes([i])) for i in range(5)]
        assert results == [True, True, True, False, False]
        assert (q.dropped, q.dropped_bytes, q.queued, q.enqueued) == (2, 2, 3, 5)
        got = [await q.get() for _ in range(3)]
        assert got == [b"\x02", b"\x03", b"\x04"]  # the two oldest went
        for data in got:
            q.record_sent(len(data))
        assert q.stats() == {"sent": 3, "sent_bytes": 3, "dropped": 2, "dropped_bytes": 2, "queued": 0}
    run(main())


def test_control_goes_first_is_never_dropped_and_overflow_means_gone():
    async def main():
        q = ReceiverQueue(media_limit=2, control_limit=2)
        q.put_media(b"m1")
        q.put_control(b"c1")
        q.put_media(b"m2")
        q.put_control(b"c2")
        from mouthpiece.rooms.hub import ReceiverGone
        with pytest.raises(ReceiverGone, match="2 control messages waiting"):
            q.put_control(b"c3")
        assert [await q.get() for _ in range(4)] == [b"c1", b"c2", b"m1", b"m2"]
        q.close()
        assert await q.get() is None
        assert q.put_media(b"late") is False
    run(main())


def test_get_waits_for_a_message():
    async def main():
        q = ReceiverQueue()
        waiter = asyncio.create_task(q.get())
        await asyncio.sleep(0)
        assert not waiter.done()
        q.put_media(b"x")
        assert await asyncio.wait_for(waiter, 1) == b"x"
    run(main())


def test_queue_limits_are_validated():
    with pytest.raises(InputError, match="media 0"):
        ReceiverQueue(media_limit=0)


# ── membership and presence ──

def test_join_tells_the_others_and_room_state_lists_everyone_else():
    async def main():
        hub = Hub(node="n1")
        a = hub.join("r", info(1, "Ada", pb.ROLE_TEACHER))
        b = hub.join("r", info(2, "Bob"))
        msgs = drain(a)
        assert cases(msgs) == ["presence"]
        assert msgs[0].presence.event == JOINED and msgs[0].presence.participant.display_name == "Bob"
        assert msgs[0].presence.participant.faps.fap_ids == [51, 52, 59, 60]
        assert drain(b) == []  # the newcomer gets the room state from the caller, nothing else
        state = codec.decode_server_message(hub.room_state(b)).room_state
        assert state.participant_id == 2 and state.room == "r"
        assert [(p.id, p.display_name, p.role) for p in state.participants] == [(1, "Ada", pb.ROLE_TEACHER)]
        assert a.want_keyframe and b.want_keyframe  # a newcomer makes every speaker send a keyframe
    run(main())


def test_participant_latency_travels_in_room_state_presence_and_between_instances():
    async def main():
        hub = Hub(node="n1")
        ada = info(1, "Ada", pb.ROLE_TEACHER)
        ada.latency_samples = 1760
        a = hub.join("r", ada)
        bob = info(2, "Bob")  # latency unknown: 0 on the wire (the field's default)
        b = hub.join("r", bob)
        state = codec.decode_server_message(hub.room_state(b)).room_state
        assert [(p.id, p.algorithmic_latency_samples) for p in state.participants] == [(1, 1760)]
        cyd = info(3, "Cyd")
        cyd.latency_samples = 2400
        hub.join("r", cyd)
        joined = [m.presence.participant for m in drain(a) if m.WhichOneof("message") == "presence"]
        assert [(p.id, p.algorithmic_latency_samples) for p in joined] == [(2, 0), (3, 2400)]
        update = codec.decode_server_message(hub.update(a, muted=True)).presence.participant
        assert update.algorithmic_latency_samples == 1760 and update.muted
        back = ParticipantInfo.from_pb(ada.to_pb(), node="n2")  # what another instance learns
        assert back.latency_samples == 1760 and back.to_pb() == ada.to_pb()
    run(main())


def test_leave_update_and_room_removal():
    async def main():
        hub = Hub()
        a, b = hub.join("r", info(1)), hub.join("r", info(2))
        drain(a)
        assert hub.update(b, muted=True) is not None
        assert hub.update(b, muted=True) is None  # no change, no message
        msgs = drain(a)
        assert cases(msgs) == ["presence"] and msgs[0].presence.event == UPDATED
        assert msgs[0].presence.participant.muted is True
        assert drain(b) == []  # not told about themselves
        assert hub.leave(b) is True and hub.leave(b) is False
        msgs = drain(a)
        assert msgs[0].presence.event == LEFT and msgs[0].presence.participant.id == 2
        assert b.queue.closed
        hub.leave(a)
        assert "r" not in hub.rooms
    run(main())


def test_room_full_and_duplicate_ids():
    async def main():
        hub = Hub(max_participants=2)
        hub.join("r", info(1))
        with pytest.raises(InputError, match="id 1 is already"):
            hub.join("r", info(1))
        hub.join("r", info(2))
        with pytest.raises(RoomFullError, match="room 'r' is full: 2 participants"):
            hub.join("r", info(3))
        hub.join("other", info(3))  # other rooms are independent
    run(main())


def test_remote_participants_count_and_are_forwarded():
    async def main():
        hub = Hub(node="here", max_participants=3)
        a = hub.join("r", info(1))
        far = info(7, "Far")
        far.node = "there"
        assert hub.remote_presence("r", JOINED, far) is True
        assert hub.remote_presence("r", JOINED, far) is False  # duplicate
        msgs = drain(a)
        assert msgs[0].presence.event == JOINED and msgs[0].presence.participant.id == 7
        assert a.want_keyframe
        far2 = info(7, "Far")
        far2.node, far2.speaking = "there", True
        assert hub.remote_presence("r", UPDATED, far2)
        assert drain(a)[0].presence.participant.speaking
        hub.join("r", info(2))
        with pytest.raises(RoomFullError):
            hub.join("r", info(3))
        # The presence store says 7 is gone: sync removes it and tells the locals.
        drain(a)
        assert hub.sync_remote("r", {}) == 1
        assert drain(a)[0].presence.event == LEFT
        assert hub.drop_remote_node("there") == 0
    run(main())


# ── fan-out and slow receivers ──

def test_relay_reaches_everyone_else_and_a_slow_receiver_only_loses_its_own_oldest():
    async def main():
        hub = Hub(media_queue=4)
        speaker, fast, slow = hub.join("r", info(1)), hub.join("r", info(2)), hub.join("r", info(3))
        for m in (speaker, fast, slow):
            drain(m)
        for i in range(10):
            assert hub.relay("r", bytes([i]), exclude=1) == 2
            fast.queue.get_nowait()  # the fast receiver keeps up
        assert speaker.queue.queued == 0
        assert fast.queue.dropped == 0 and slow.queue.dropped == 6
        assert [slow.queue.get_nowait() for _ in range(4)] == [bytes([i]) for i in range(6, 10)]
        assert hub.relay("nowhere", b"x") == 0
    run(main())


def test_pump_sends_counts_and_a_dead_socket_is_removed_and_others_told():
    async def main():
        hub = Hub()
        a, b = hub.join("r", info(1)), hub.join("r", info(2))
        drain(a)
        sent = []

        async def ok_send(data):
            sent.append(data)

        async def broken_send(data):
            raise ConnectionResetError("peer reset")

        removed = []

        def on_dead(m):
            removed.append(m.id)
            hub.leave(m, reason="dead")

        ta = asyncio.create_task(pump(a, ok_send, on_dead=on_dead))
        tb = asyncio.create_task(pump(b, broken_send, on_dead=on_dead))
        hub.relay("r", b"media", exclude=1)  # for b: its socket is dead
        await asyncio.wait_for(tb, 1)
        assert removed == [2] and hub.removed_dead == 1
        async with asyncio.timeout(1):  # a's pump sends b's LEFT
            while not sent:
                await asyncio.sleep(0)
        assert [codec.decode_server_message(d).presence.event for d in sent] == [LEFT]
        assert a.queue.sent == 1 and a.queue.sent_bytes == len(sent[0])
        hub.leave(a)
        await asyncio.wait_for(ta, 1)  # closed queue ends the pump
    run(main())


def test_pump_stall_timeout_marks_the_receiver_dead():
    async def main():
        hub = Hub()
        a = hub.join("r", info(1))
        never = asyncio.Event()

        async def stuck_send(data):
            await never.wait()

        dead = []
        a.queue.put_media(b"x")
        await asyncio.wait_for(pump(a, stuck_send, on_dead=lambda m: dead.append(m.id), stall_timeout_s=0.05), 2)
        assert dead == [1] and a.queue.queued == 0
    run(main())


def test_control_overflow_removes_a_receiver_that_never_reads():
    async def main():
        hub = Hub(control_queue=3)
        reader = hub.join("r", info(1))
        ghost = hub.join("r", info(2))
        readers, seen = [reader], []
        for pid in range(3, 8):  # five joins; everyone reads but the ghost
            for m in readers:
                seen += [(m.id, x.presence.event, x.presence.participant.id) for x in drain(m)]
            readers.append(hub.join("r", info(pid)))
        assert 2 not in hub.rooms["r"].local and hub.removed_dead == 1
        assert set(hub.rooms["r"].local) == {1, 3, 4, 5, 6, 7}
        assert (1, LEFT, 2) in seen
        assert ghost.gone
    run(main())


# ── voice activity ──

def test_voice_activity_hysteresis_and_hangover():
    vad = VoiceActivity(on_dbfs=-40, off_dbfs=-46, hangover_s=0.1)
    sr = 16000
    loud = (0.1 * np.sin(np.arange(320) / 5)).astype(np.float32)  # ≈ -23 dBFS
    between = np.full(320, 10 ** (-43 / 20), np.float32)  # -43 dBFS: neither on nor off
    quiet = np.zeros(320, np.float32)
    assert vad.push(quiet, sr) is None and not vad.speaking
    assert vad.push(between, sr) is None  # below the on threshold
    assert vad.push(loud, sr) is True
    assert vad.push(between, sr) is None  # above the off threshold: still speaking
    assert [vad.push(quiet, sr) for _ in range(4)] == [None, None, None, None]  # 80 ms < hangover
    assert vad.push(quiet, sr) is False
    assert VoiceActivity.level_dbfs(np.full(10, 16384, np.int16)) == pytest.approx(-6.02, abs=0.01)
    assert vad.reset() is None
    with pytest.raises(InputError, match="off_dbfs -30"):
        VoiceActivity(on_dbfs=-40, off_dbfs=-30)
