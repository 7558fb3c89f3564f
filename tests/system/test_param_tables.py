"""The README's parameter table is the code's: `psfcam params sweep` prints the table generated from
the sweep's declared parameters, and pipeline/README.md holds exactly that text between its markers."""

import json
import os
import re
import subprocess
import unittest

from daemon_fixture import PSFCAM

ROOT = os.path.realpath(os.environ.get("PSFCAM_SOURCE_DIR", os.path.join(os.path.dirname(__file__), "..", "..")))
BLOCK = re.compile(r"<!-- sweep-params:begin[^>]*-->\n(.*?)<!-- sweep-params:end -->", re.S)


class ParamTableTest(unittest.TestCase):
    def test_readme_table_matches_the_declared_parameters(self):
        table = subprocess.run([PSFCAM, "params", "sweep"], capture_output=True, text=True, check=True,
                               timeout=60).stdout
        with open(os.path.join(ROOT, "pipeline", "README.md")) as f:
            m = BLOCK.search(f.read())
        self.assertIsNotNone(m, "pipeline/README.md has no sweep-params block")
        self.assertEqual(m.group(1), table, "pipeline/README.md's table is stale: paste `psfcam params sweep`")

    def test_schema_gives_every_key_a_type_default_and_description(self):
        schema = json.loads(subprocess.run([PSFCAM, "--json", "params", "sweep"], capture_output=True, text=True,
                                           check=True, timeout=60).stdout)
        self.assertGreaterEqual(len(schema), 40)
        for key, s in schema.items():
            self.assertIn(s["type"], {"integer", "number", "boolean", "string"}, key)
            self.assertIn("default", s, key)
            self.assertTrue(s["description"], key)
        self.assertEqual(schema["method"]["enum"], ["zhou", "dog"])
        self.assertEqual(schema["d"]["default"], 7)


if __name__ == "__main__":
    unittest.main()
