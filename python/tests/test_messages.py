"""The package's own checks: run with `python -m unittest discover python/tests`."""

import copy
import ctypes
import unittest

from cotbus import messages as msg
from cotbus.text import goal_sentence


class LayoutCheck(unittest.TestCase):
    def test_the_shipped_layouts_match_the_schema(self):
        msg.check_layouts(msg.SCHEMA)

    def test_a_moved_field_is_named(self):
        schema = copy.deepcopy(msg.SCHEMA)
        obs = next(m for m in schema["messages"] if m["type_name"] == "cotbus::Observation")
        step = next(f for f in obs["fields"] if f["name"] == "step")
        step["offset"] += 4
        with self.assertRaisesRegex(msg.SchemaMismatch, r"cotbus::Observation field 5"):
            msg.check_layouts(schema)

    def test_a_type_the_package_lacks_is_named(self):
        schema = copy.deepcopy(msg.SCHEMA)
        schema["messages"].append({"type_name": "cotbus::New", "size": 8, "alignment": 8, "fields": []})
        with self.assertRaisesRegex(msg.SchemaMismatch, r"cotbus::New: no ctypes structure"):
            msg.check_layouts(schema)

    def test_type_names_are_what_iceoryx2_compares(self):
        import iceoryx2 as iox2

        self.assertEqual(iox2.get_type_name(msg.TokenHeader), "cotbus::TokenHeader")
        self.assertEqual(iox2.get_type_name(ctypes.c_uint32), "u32")

    def test_fixed_strings_read_to_the_first_nul(self):
        h = msg.TokenHeader()
        h.policy_name[:11] = b"entity_swap"
        self.assertEqual(h.policy, "entity_swap")


class Text(unittest.TestCase):
    def test_the_goal_sentence_is_found_in_any_case(self):
        cot = "The milk (left) is here. the Immediate goal is to acquire the milk. Then place it."
        self.assertEqual(goal_sentence(cot), "the Immediate goal is to acquire the milk")
        self.assertIsNone(goal_sentence("no goal here"))


if __name__ == "__main__":
    unittest.main()


class InterceptorControl(unittest.TestCase):
    """The Python interceptor's control gate, as cotbus-interceptor's: a Set needs the control
    key's tag and a date after the last one taken; an unknown policy is refused by name."""

    def setUp(self):
        import hashlib
        import hmac

        from cotbus.roles import Interceptor, _Hop

        self.key = bytes(range(32))
        self.interceptor = Interceptor()
        self.interceptor.policies = {"py_swap": lambda text, seed, header: text}
        self.interceptor._key = self.key
        self.interceptor._last_issued_ns = 1_000
        self.interceptor._hops = {"cot": _Hop("passthrough"), "instruction": _Hop("passthrough")}

        def signed(spec, issued_ns, key=self.key):
            req = msg.ControlRequest(schema_version=msg.SCHEMA_VERSION, op=1, hop=0, issued_ns=issued_ns)
            raw = spec.encode()
            req.spec[: len(raw)] = raw
            tag = hmac.new(key, b"cotbus/control/v1" + bytes(req), hashlib.sha256).digest()
            req.mac[:] = tag
            return req

        self.signed = signed

    def test_a_signed_fresh_set_is_taken_and_a_replay_is_not(self):
        r = self.interceptor._control(self.signed("py_swap:seed=3", 2_000))
        self.assertEqual((r.status, r.generation), (0, 2))
        self.assertEqual(self.interceptor._hops["cot"].spec, "py_swap:seed=3")
        again = self.interceptor._control(self.signed("passthrough", 2_000))
        self.assertEqual(again.status, 1)
        self.assertIn("dated before", again.text)

    def test_an_unsigned_or_foreign_set_and_an_unknown_policy_are_refused(self):
        unsigned = self.signed("py_swap", 3_000)
        unsigned.mac[:] = bytes(32)
        self.assertIn("unauthenticated", self.interceptor._control(unsigned).text)
        self.assertEqual(self.interceptor._control(self.signed("py_swap", 3_000, key=bytes(32))).status, 1)
        r = self.interceptor._control(self.signed("entity_swap", 4_000))
        self.assertEqual(r.status, 1)
        self.assertIn("known: passthrough, py_swap", r.text)
        self.assertEqual(self.interceptor._hops["cot"].generation, 1)

    def test_the_digest_is_the_rust_sides(self):
        from cotbus.roles import spec_digest

        # The digest every passthrough record carries (cotbus run's delivered.cot.digest).
        self.assertEqual("%016x" % spec_digest("passthrough"), "8fd4997941b134f5")
