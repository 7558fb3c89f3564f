"""The repository stands alone: no tracked file refers to documents kept outside it, and every
relative link in a markdown file resolves to a file or folder inside the repository."""

import os
import re
import subprocess
import unittest

ROOT = os.path.realpath(os.environ.get("PSFCAM_SOURCE_DIR", os.path.join(os.path.dirname(__file__), "..", "..")))

# Names of documents that are not part of the repository (spelled in pieces so that this file
# does not match itself).
FORBIDDEN = [
    re.compile(r"\b" + "DESIGN" + r"\.md\b"),
    re.compile(r"\b" + "METHODS" + r"\.md\b"),
    re.compile(r"docs/" + "cli" + r"\.md\b"),
    re.compile(r"\.\./" + "shared" + r"\b"),
    re.compile(r"/work/" + "shared" + r"\b"),
    re.compile(r"\b" + "seed" + r"/000_"),
]

# [text](target) and ![alt](target); the target ends at whitespace or the closing bracket.
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
EXTERNAL = re.compile(r"^(?:[a-zA-Z][a-zA-Z0-9+.-]*:|#)")  # http:, mailto:, an anchor in the same file


def tracked_files(root):
    """Files git tracks under root; without git (an exported tree), every file outside build dirs."""
    try:
        out = subprocess.run(["git", "-C", root, "ls-files", "-z"], capture_output=True, check=True).stdout
        files = [f for f in out.decode().split("\0") if f]
        if files:
            return files
    except (OSError, subprocess.CalledProcessError):
        pass
    files = []
    for d, dirs, names in os.walk(root):
        dirs[:] = [x for x in dirs if not x.startswith(".") and not x.startswith("build")]
        files += [os.path.relpath(os.path.join(d, n), root) for n in names]
    return files


def read_text(path):
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    if b"\0" in data[:8192]:
        return None  # binary (images, TIFFs)
    return data.decode("utf-8", errors="replace")


def forbidden_references(root, files):
    hits = []
    for rel in files:
        text = read_text(os.path.join(root, rel))
        if text is None:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if any(p.search(line) for p in FORBIDDEN):
                hits.append(f"{rel}:{n}: {line.strip()[:120]}")
    return hits


def broken_links(root, files):
    broken = []
    for rel in files:
        if not rel.endswith(".md"):
            continue
        text = read_text(os.path.join(root, rel))
        if text is None:
            continue
        text = re.sub(r"```.*?```", "", text, flags=re.S)  # code blocks hold no links
        for target in LINK.findall(text):
            if EXTERNAL.match(target):
                continue
            path = target.split("#", 1)[0]
            full = os.path.realpath(os.path.join(root, os.path.dirname(rel), path))
            inside = full == root or full.startswith(root + os.sep)
            if not inside or not os.path.exists(full):
                broken.append(f"{rel}: ({target})")
    return broken


# A path to a markdown file that starts at one of the repository's top-level folders
# (`docs/results/sweep/scenes.md`, `pipeline/README_coded.md`), anywhere in a tracked file.
DOC_PATH = re.compile(r"(?<![\w./-])([A-Za-z0-9_-]+(?:/[A-Za-z0-9_.-]+)+\.md)\b")


def missing_doc_paths(root, files):
    top = {f.split("/", 1)[0] for f in files if "/" in f}
    missing = []
    for rel in files:
        text = read_text(os.path.join(root, rel))
        if text is None:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            for path in DOC_PATH.findall(line):
                if path.split("/", 1)[0] in top and not os.path.exists(os.path.join(root, path)):
                    missing.append(f"{rel}:{n}: {path}")
    return missing


class RepositoryStandsAlone(unittest.TestCase):
    def setUp(self):
        self.files = tracked_files(ROOT)
        self.assertIn("README.md", self.files)

    def test_no_file_refers_to_documents_outside_the_repository(self):
        hits = forbidden_references(ROOT, self.files)
        self.assertEqual(hits, [], "files refer to documents outside the repository:\n" + "\n".join(hits))

    def test_every_relative_markdown_link_resolves_inside_the_repository(self):
        broken = broken_links(ROOT, self.files)
        self.assertEqual(broken, [], "links that do not resolve inside the repository:\n" + "\n".join(broken))

    def test_every_named_document_path_exists(self):
        own = os.path.relpath(os.path.realpath(__file__), ROOT)  # its self-test names missing files
        missing = missing_doc_paths(ROOT, [f for f in self.files if f != own])
        self.assertEqual(missing, [], "documents named but not in the repository:\n" + "\n".join(missing))

    def test_methods_document_exists_and_cites_the_thesis_by_chapter(self):
        text = read_text(os.path.join(ROOT, "docs", "methods.md"))
        self.assertIsNotNone(text, "docs/methods.md is missing")
        for chapter in ("ch. 3", "ch. 4", "ch. 5", "ch. 6"):
            self.assertIn(chapter, text)


class CheckersCatchWhatTheyShould(unittest.TestCase):
    """The checks above pass vacuously if the patterns never match; these keep them honest."""

    def test_forbidden_names_are_caught(self):
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            for i, s in enumerate(["see " + "DESIGN" + ".md", "(" + "METHODS" + ".md §4)", "../" + "shared/x"]):
                with open(os.path.join(d, f"f{i}.cpp"), "w") as f:
                    f.write("// ok\n// " + s + "\n")
            with open(os.path.join(d, "clean.cpp"), "w") as f:
                f.write("// docs/methods.md §4, thesis eq 6.13\n")
            hits = forbidden_references(d, sorted(os.listdir(d)))
            self.assertEqual(len(hits), 3, hits)
            self.assertTrue(all(":2:" in h for h in hits), hits)

    def test_named_document_paths_that_do_not_exist_are_caught(self):
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            os.makedirs(os.path.join(d, "docs"))
            open(os.path.join(d, "docs", "a.md"), "w").close()
            with open(os.path.join(d, "x.cpp"), "w") as f:
                f.write("// docs/a.md, docs/gone.md, /usr/share/doc/x/y.md, other/z.md\n")
            missing = missing_doc_paths(d, ["docs/a.md", "x.cpp"])
            self.assertEqual(missing, ["x.cpp:1: docs/gone.md"])

    def test_links_outside_or_missing_are_caught(self):
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            root = os.path.realpath(d)
            os.makedirs(os.path.join(root, "docs"))
            open(os.path.join(root, "docs", "a.md"), "w").close()
            with open(os.path.join(root, "README.md"), "w") as f:
                f.write("[ok](docs/a.md) [anchor](docs/a.md#x) [web](https://example.org) [self](#top)\n"
                        "[gone](docs/b.md) ![img](../outside.png)\n```\n[code](not/a/link.md)\n```\n")
            broken = broken_links(root, ["README.md", "docs/a.md"])
            self.assertEqual(sorted(broken), ["README.md: (../outside.png)", "README.md: (docs/b.md)"])


if __name__ == "__main__":
    unittest.main()
