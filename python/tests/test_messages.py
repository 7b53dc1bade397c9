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
