"""The docs pages generated from code (docs/generate.py) are what the code gives now."""
import importlib.util
import shutil
import subprocess
import sys

from tests.scripts import ROOT

SCRIPT = ROOT / "docs" / "generate.py"


def generator():
    """docs/generate.py as a module (docs/ is no package)."""
    spec = importlib.util.spec_from_file_location("docs_generate", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True)


def test_every_generated_page_is_current():
    gen = generator()
    assert set(gen.PAGES) == {"schema.md", "scene-files.md"}
    assert gen.stale_pages() == [], "stale docs: run python docs/generate.py"


def test_the_pages_hold_the_tables_the_code_validates_against():
    from chid.schema import FIELDS, root_attrs_markdown, schema_markdown
    from policy.task.scenes_file import fields_markdown

    schema = (ROOT / "docs" / "schema.md").read_text()
    assert schema_markdown() in schema and root_attrs_markdown() in schema
    assert all(f"| `{f.name}` |" in schema for f in FIELDS)
    scenes = (ROOT / "docs" / "scene-files.md").read_text()
    assert scenes.startswith("# Scene files\n\nA scene file is a JSON file")
    assert fields_markdown() in scenes


def test_check_names_each_stale_page_and_writing_makes_it_current(tmp_path):
    shutil.copy(ROOT / "docs" / "schema.md", tmp_path / "schema.md")   # current
    (tmp_path / "scene-files.md").write_text("# Scene files\n\nan old table\n")
    done = run("--check", "--docs", tmp_path)
    assert done.returncode == 1 and done.stdout == ""
    assert done.stderr.splitlines() == [
        f"{tmp_path / 'scene-files.md'} is stale: run python docs/generate.py"]
    (tmp_path / "schema.md").unlink()                                   # missing counts as stale
    assert [line.split()[0] for line in run("--check", "--docs", tmp_path).stderr.splitlines()] \
        == [str(tmp_path / "schema.md"), str(tmp_path / "scene-files.md")]
    written = run("--docs", tmp_path)
    assert written.returncode == 0 and "0 of 2 pages were current" in written.stdout
    assert (tmp_path / "schema.md").read_text() == (ROOT / "docs" / "schema.md").read_text()
    assert run("--check", "--docs", tmp_path).returncode == 0
    again = run("--docs", tmp_path)
    assert again.returncode == 0 and again.stdout == "2 of 2 pages were current\n"
