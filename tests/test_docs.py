"""The documentation says what the code does: the README's two commands are what CI runs, links lead
somewhere, and the code cites the contract in docs/, not a file outside the repository."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def bash_blocks(text):
    return re.findall(r"```bash\n(.*?)\n```", text, re.S)


def test_the_readme_has_two_commands_and_ci_runs_the_second():
    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    setup, tests = bash_blocks(quick)
    assert "rimr-sim generate --meshes assets/cars" in setup and "\n" not in setup
    assert tests.endswith("python -m pytest -q") and "\n" not in tests
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()
    assert ci[-1] == tests
    for command in (setup, tests):
        assert "-c constraints.txt" in command and "torch==2.13.0" in command


def test_relative_links_in_the_docs_resolve():
    broken = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#\s]+)[^)]*\)", doc.read_text()):
            if "://" not in target and not (doc.parent / target).exists():
                broken.append(f"{doc.relative_to(ROOT)} -> {target}")
    assert broken == []


def test_the_code_cites_docs_in_the_repository():
    cited = []
    for path in sorted(p for folder in ("simulator", "dataset", "models", "cli") for p in (ROOT / folder).rglob("*")
                       if p.suffix in (".py", ".toml")):
        text = path.read_text()
        if "DESIGN.md" in text:
            cited.append(str(path.relative_to(ROOT)))
        for doc in re.findall(r"docs/[\w/.-]+\.md", text):
            assert (ROOT / doc).is_file(), f"{path.relative_to(ROOT)} cites {doc}"
    assert cited == []
