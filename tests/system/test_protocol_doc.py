"""docs/protocol.md documents every method, parameter, event and error code of proto/schema/methods.json."""

import json
import os
import re
import subprocess
import sys
import unittest

ROOT = os.environ.get("PSFCAM_SOURCE_DIR", os.path.join(os.path.dirname(__file__), "..", ".."))


class ProtocolDoc(unittest.TestCase):
    def setUp(self):
        self.schema = json.load(open(os.path.join(ROOT, "proto", "schema", "methods.json")))
        self.doc = open(os.path.join(ROOT, "docs", "protocol.md")).read()

    def test_every_method_and_parameter_is_documented(self):
        for name, m in self.schema["methods"].items():
            self.assertIn(f"### `{name}`", self.doc, name)
            ps = m["params"]
            if "$ref" in ps:
                ps = self.schema["definitions"][ps["$ref"]]
            section = self.doc.split(f"### `{name}`", 1)[1].split("\n### ", 1)[0]
            for p in ps.get("properties", {}):
                self.assertIn(f"`{p}`", section, f"{name}.{p}")

    def test_every_mode_parameter_event_and_error_is_documented(self):
        for mode, s in self.schema["capture_modes"].items():
            section = self.doc.split(f"### mode `{mode}`", 1)[1].split("\n### ", 1)[0]
            for p in s["properties"]:
                self.assertIn(f"`{p}`", section, f"{mode}.{p}")
        for e in self.schema["events"]:
            self.assertRegex(self.doc, rf"\| `{re.escape(e)}` \|")
        for code, e in self.schema["errors"].items():
            self.assertIn(f"| {code} | `{e['name']}` |", self.doc)

    def test_document_is_regenerated_from_the_schema(self):
        rc = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "gen-protocol-doc.py"), "--check"]).returncode
        self.assertEqual(rc, 0, "docs/protocol.md is stale: run scripts/gen-protocol-doc.py")


if __name__ == "__main__":
    unittest.main()
