"""The ctypes mirrors against ``schemas/wire.json``, which the Rust side generates from its own
definitions and checks in ``shared/transport/src/description.rs``: one description, two tests, so
the languages cannot drift apart."""

import ctypes
import json
import os
import unittest

from r3dp_client import client, wire

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
WIRE_JSON = os.path.join(ROOT, "schemas", "wire.json")

CTYPE_OF = {"u32": ctypes.c_uint32, "u64": ctypes.c_uint64, "f64": ctypes.c_double}


def element_and_shape(ctype):
    """(element ctype, shape) of a possibly nested ctypes array type."""
    shape = []
    while hasattr(ctype, "_length_"):
        shape.append(ctype._length_)
        ctype = ctype._type_
    return ctype, shape


class LayoutTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        with open(WIRE_JSON) as f:
            cls.desc = json.load(f)

    def test_schema_version_and_constants(self):
        d = self.desc
        self.assertEqual(wire.SCHEMA_VERSION, d["schema_version"])
        for name, value in d["constants"].items():
            self.assertEqual(getattr(wire, name), value, name)
        self.assertEqual(wire.proprio_offset(1, 1, 3), 16)  # 9 pixel bytes → 16
        self.assertEqual(wire.MAX_ROOT_AND_PREFIX, d["runtime"]["max_root_and_prefix_bytes"])
        self.assertEqual(wire.PIXEL_FORMAT, d["pixel_format"])
        self.assertEqual(wire.DTYPE, d["dtype"])
        self.assertEqual(wire.TENSOR_KIND, d["tensor_kind"])
        self.assertEqual(wire.STAGE, d["stage"])

    def test_payload_element(self):
        e = self.desc["payload_element"]
        self.assertEqual((wire.BLOCK_TYPE_NAME, wire.BLOCK, wire.BLOCK),
                         (e["type_name"], e["size"], e["align"]))

    def test_every_header_matches_field_by_field(self):
        headers = self.desc["headers"]
        self.assertEqual(set(headers), set(wire.HEADERS))
        for name, spec in headers.items():
            cls = wire.HEADERS[name]
            with self.subTest(header=name):
                self.assertEqual(cls.type_name(), spec["type_name"])
                self.assertEqual(ctypes.sizeof(cls), spec["size"])
                self.assertEqual(ctypes.alignment(cls), spec["align"])
                self.assertEqual([f[0] for f in cls._fields_], [f["name"] for f in spec["fields"]])
                for (fname, ftype), f in zip(cls._fields_, spec["fields"]):
                    self.assertEqual(getattr(cls, fname).offset, f["offset"], f"{name}.{fname}")
                    elem, shape = element_and_shape(ftype)
                    self.assertEqual(shape, f["shape"], f"{name}.{fname}")
                    want = wire.HEADERS.get(f["type"]) or CTYPE_OF[f["type"]]
                    self.assertIs(elem, want, f"{name}.{fname}")

    def test_streams_and_qos(self):
        streams = self.desc["streams"]
        self.assertEqual([s["name"] for s in streams], list(wire.STREAMS))
        for s in streams:
            mine = wire.STREAMS[s["name"]]
            with self.subTest(stream=s["name"]):
                self.assertEqual(mine["header"].__name__, s["header"])
                self.assertEqual(mine["max_subscribers"], s["max_subscribers"])
                rt = s["realtime"]
                self.assertEqual(mine["realtime"], (rt["kind"], rt["depth"]))
                self.assertEqual(wire.qos(mine["realtime"]), (
                    rt["subscriber_max_buffer_size"], rt["history_size"],
                    rt["enable_safe_overflow"]))
        det = self.desc["deterministic_delivery"]
        self.assertEqual(wire.DETERMINISTIC_DELIVERY, (det["kind"], det["depth"]))
        # The constants the client opens its services with.
        svc = self.desc["service"]
        self.assertEqual((svc["max_publishers"], svc["subscriber_max_borrowed_samples"],
                          svc["publisher_max_loaned_samples"]),
                         (wire.MAX_PUBLISHERS, wire.SUBSCRIBER_MAX_BORROWED_SAMPLES,
                          wire.PUBLISHER_MAX_LOANED_SAMPLES))
        self.assertEqual((svc["event"]["notifier_created_event"], svc["event"]["max_notifiers"]),
                         (wire.NOTIFIER_CREATED_EVENT, wire.MAX_NOTIFIERS))
        self.assertEqual(svc["event"]["max_listeners"], "max_subscribers + 1")
        self.assertEqual(self.desc["payload_element"]["type_variant"], "dynamic")

    def test_prefix_rule(self):
        fnv = self.desc["runtime"]["fnv1a32"]
        self.assertEqual((fnv["offset_basis"], fnv["prime"]), (0x811C9DC5, 0x01000193))
        # FNV-1a-32 of the empty string is the offset basis; of "a" a known value.
        self.assertEqual(client._fnv1a32(b""), 0x811C9DC5)
        self.assertEqual(client._fnv1a32(b"a"), 0xE40C292C)
        p = client.shm_prefix("demo")
        self.assertRegex(p, r"^r3dp[0-9a-f]{8}_$")
        for bad in ("", "Upper", "-lead", "sl/ash", "x" * 33, "caf\u00e9", "a\u00b2"):
            with self.assertRaises(ValueError, msg=bad):
                client.check_namespace(bad)
        client.check_namespace("pipeline-1_a")


class StaleStepTest(unittest.TestCase):
    """The cases of the Rust camera's rule (``services/pipeline/src/wire.rs`` stale_tests)."""

    def header(self):
        h = wire.ActionChunkHeader()
        h.t_obs_ns, h.dt_ns, h.horizon, h.action_dim = 1_000, 100, 8, 10
        return h

    def test_receding(self):
        h = self.header()
        self.assertEqual(wire.stale_steps(h, 999), 0)
        self.assertEqual(wire.stale_steps(h, 1_000), 1)
        self.assertEqual(wire.stale_steps(h, 1_250), 3)
        self.assertEqual(wire.stale_steps(h, 10_000), 8)

    def test_chunk_execution(self):
        h = self.header()
        # Step k drives [t_obs + k·dt, t_obs + (k+1)·dt): back within the first period, none stale.
        self.assertEqual(wire.stale_steps(h, 1_099, 8), 0)
        self.assertEqual(wire.stale_steps(h, 1_100, 8), 1)
        self.assertEqual(wire.stale_steps(h, 1_250, 8), 2)
        self.assertEqual(wire.stale_steps(h, 10_000, 4), 4)


if __name__ == "__main__":
    unittest.main()
