"""The README's two commands are the ones the project runs: the test command is what .ci/run
runs, verbatim, and both commands name files, configs and extras that exist."""

import pathlib
import re
import tomllib

REPO = pathlib.Path(__file__).resolve().parent.parent


def _commands():
    """The README's bash blocks under "## The two commands": (main command, test command)."""
    text = (REPO / "README.md").read_text()
    section = text.split("## The two commands", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```bash\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 2, f"README.md, 'The two commands': expected 2 bash blocks, found {len(blocks)}"
    return [b.strip() for b in blocks]


def test_ci_runs_the_readme_test_command_verbatim():
    _, test_command = _commands()
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    assert test_command in ci, f".ci/run does not run the README's test command {test_command!r}"


def test_readme_commands_name_what_exists():
    main, test_command = _commands()
    config = re.search(r"--config (\S+)", main).group(1)
    assert (REPO / config).is_file(), config
    assert (REPO / "train.py").is_file()
    extras = re.findall(r'-e "\.\[(\w+)\]"', main)
    optional = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert extras and all(e in optional for e in extras), (extras, sorted(optional))
    if " -n " in test_command:  # pytest-xdist's option: the dev extra must install it
        assert any(d.startswith("pytest-xdist") for d in optional["dev"]), optional["dev"]
