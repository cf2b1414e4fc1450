"""The link emulator's streams publish in the order their link model hands messages out.

A stream releases what is due from two threads: zenoh's callback thread, on each arrival, and the
emulator's main loop, when something held falls due. zenoh's ``put`` lets go of the GIL, so one thread
can be inside it with message k when the other releases k + 1; k + 1 must still go out after k.
"""

from __future__ import annotations

import threading

from common.config import LinkDirection
from common.messages import MASTER_STATE, MasterState, envelope
from common.wire import encode
from scenarios.link.emulator import _Origin, _Stream
from scenarios.link.model import link_from_config

MS = 1_000_000
#: How long the publish of the first message waits to be overtaken (it is not, once the fix holds).
OVERTAKE_WAIT_S = 0.5


def _state(seq: int) -> bytes:
    return encode(MasterState(**envelope(seq, seq, 0, "1"), position_m=0.0, velocity_m_per_s=0.0,
                              operator_force_N=0.0, feedback_force_N=0.0, reference_m=0.0, tick=seq))


class _SlowFirstPut:
    """A publisher whose first ``put`` stays inside until another message is published or a timeout.

    It records the payloads in the order they were published.
    """

    def __init__(self) -> None:
        self.payloads: list[bytes] = []
        self.inside = threading.Event()
        self.overtaken = threading.Event()

    def put(self, payload: bytes) -> None:
        if not self.inside.is_set():
            self.inside.set()
            self.overtaken.wait(OVERTAKE_WAIT_S)
        else:
            self.overtaken.set()
        self.payloads.append(payload)


def test_a_message_being_published_is_not_overtaken_by_the_next_one() -> None:
    published = _SlowFirstPut()
    # 1 ms of delay, so that each arrival is held and released later, by whichever thread comes first.
    model = link_from_config("master_to_slave", LinkDirection(delay_ms=1.0), 0)
    stream = _Stream(MASTER_STATE, MasterState, model, published, None, _Origin())  # type: ignore[arg-type]
    stream.arrive(_state(0), 0)  # the link's time origin; due at 1 ms
    stream.arrive(_state(1), MS // 2)  # due at 1.5 ms
    assert not published.payloads
    # The main loop releases message 0 at 1 ms and is inside put when the callback thread releases at 2 ms.
    main_loop = threading.Thread(target=stream.release, args=(MS,))
    main_loop.start()
    try:
        assert published.inside.wait(5), "message 0 was never published"
        stream.release(2 * MS)
    finally:
        main_loop.join()
    assert published.payloads == [_state(0), _state(1)]
