"""The client's ports against each other, without a pipeline: an action publisher made here plays
the policy (same services, QoS and header as the Rust one)."""

import ctypes
import os
import unittest

import iceoryx2 as iox2
import numpy as np

from r3dp_client import ActionSubscriber, Connection, WireError, wire

H, D = 8, 10


class FakePolicy:
    def __init__(self, ns):
        self.conn = Connection(ns, "fake-policy")
        pubsub, event = self.conn.services("actions", wire.STREAMS["actions"]["realtime"])
        self.blocks = -(-(H * D * 4) // wire.BLOCK)
        self.pub = (
            pubsub.publisher_builder()
            .initial_max_slice_len(self.blocks)
            .allocation_strategy(iox2.AllocationStrategy.Static)
            .max_loaned_samples(wire.PUBLISHER_MAX_LOANED_SAMPLES)
            .backpressure_strategy(iox2.BackpressureStrategy.RetryUntilDelivered)
            .create()
        )
        self.seq = 0

    def send(self, value, obs_frame_id, schema_version=wire.SCHEMA_VERSION):
        s = self.pub.loan_slice_uninit(self.blocks)
        a = np.ctypeslib.as_array((ctypes.c_float * (H * D)).from_address(s.payload_ptr))
        a[:] = value
        h = s.user_header().contents
        ctypes.memset(ctypes.addressof(h), 0, ctypes.sizeof(h))
        h.obs_frame_id, h.t_obs_ns, h.dt_ns, h.horizon, h.action_dim = obs_frame_id, 1_000, 100, H, D
        h.meta.schema_version, h.meta.seq, h.meta.payload_bytes = schema_version, self.seq, H * D * 4
        h.meta.header_bytes = ctypes.sizeof(h)
        self.seq += 1
        s.assume_init().send()


class PortsTest(unittest.TestCase):
    def test_a_kept_view_holds_its_sample_and_released_chunks_do_not(self):
        ns = f"py-ports-{os.getpid()}"
        sub = ActionSubscriber(ns)
        policy = FakePolicy(ns)
        policy.send(0.0, 100)
        c = sub.next(timeout=2.0)
        self.assertEqual((c.obs_frame_id, c.horizon, c.action_dim), (100, H, D))
        kept = c.actions
        c.release()
        del c
        # Chunks received and released one by one: the kept view takes one of the two borrows,
        # a released chunk none (its header is a copy).
        for k in range(1, 8):
            policy.send(float(k), 100 + k)
            c = sub.next(timeout=2.0)
            self.assertEqual(c.actions[0, 0], float(k))
            self.assertEqual(c.step_time_ns(3), 1_300)
            self.assertEqual(c.stale_steps(now_ns=1_250), 3)
            self.assertEqual(c.step_due(now_ns=1_250), 2)
            self.assertIsNone(c.step_due(now_ns=1_800))
            c.release()
        self.assertTrue((kept == 0.0).all(), "the kept chunk was reused under its view")
        self.assertFalse(kept.flags.writeable)
        self.assertEqual((sub.received, sub.dropped), (8, 0))
        # A chunk of another schema version is refused; the next one is not counted as a drop.
        policy.send(1.0, 200, schema_version=wire.SCHEMA_VERSION + 1)
        with self.assertRaises(WireError):
            sub.next(timeout=2.0)
        policy.send(2.0, 201)
        self.assertEqual(sub.next(timeout=2.0).obs_frame_id, 201)
        self.assertEqual(sub.dropped, 0)


if __name__ == "__main__":
    unittest.main()
