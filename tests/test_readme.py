"""Every code block of README.md and docs/*.md is checked: a documented snippet or command that breaks
fails CI.

* ```python blocks run, per file in order, in one namespace per file, against the tiny models. The blocks
  name real checkpoints ("VGGT-1B", "vgg-ttt", the id "facebook/VGGT-1B") and a photo folder; here those are
  a Hugging Face-style folder of the tiny fixture VGGT weights (track head included; the id resolves to it
  through an offline hub cache), the bundled (trained) demo VGG-T³ and the bundled example photos, in a
  fresh folder per file. The blocks' 294×518 random arrays become 42×70 (the
  tiny models' own scale, query points scaled with them): at 294×518 the README's blocks compiled ~15
  programs and took 160–270 s of the suite; each replaced text must still be in the docs.
* ```bash blocks: every command that runs one of the project's command lines (infer.py, eval.py, train.py,
  vggt3-*) or a benchmarks/ script has its arguments parsed by that program's real parser — its `main`
  runs until argparse has parsed them, then stops — and every flag it names must be one of the parser's
  own (argparse would also accept an abbreviation). The rule for the rest: programs in NOT_RUN (package
  managers, git, hf, file commands, linters), `python -m` of a module in NOT_RUN_MODULES, `bash` of a
  script in NOT_RUN_SCRIPTS and a user's own script in USER_SCRIPTS are not run; any other program fails
  until this rule names it.
* Blocks without a language are text (file trees); any other language fails.
"""

import argparse
import contextlib
import functools
import glob
import importlib
import importlib.util
import io
import os
import re
import shlex
import shutil
import sys
import tomllib
from unittest import mock

import pytest
from safetensors.numpy import load_file, save_file
from util import assemble_weights, fixture_path

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, "README.md")
README_MAX_BYTES = 12_000
DOCS = ["README.md"] + sorted(os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, "docs", "*.md")))

# docs text -> what the test runs instead (the tiny models' scale)
SHRINK = {"294, 518": "42, 70", "[[100.0, 50.0], [400.0, 250.0]]": "[[14.0, 7.0], [56.0, 35.0]]",
          # VGG-T³'s hub id: the bundled (trained) demo VGG-T³ under vgg-ttt/ (the fixture VGGT, random
          # weights, predicts infinite focal lengths on photos, which reconstruct refuses)
          '"nvidia/vgg-ttt"': '"vgg-ttt"'}

# the rule for shell commands that are not the project's own programs
PROJECT_CLIS = {"infer.py": "infer", "eval.py": "eval", "train.py": "train",
                "vggt3-infer": "infer", "vggt3-eval": "eval", "vggt3-train": "train"}  # -> cli.entry.COMMANDS
NOT_RUN = {"pip", "pip3", "git", "hf", "wget", "mkdir", "cp", "ruff", "tensorboard"}
NOT_RUN_MODULES = {"venv", "pip", "pytest"}
NOT_RUN_SCRIPTS = {".ci/run"}
USER_SCRIPTS = {"my_script.py"}  # stands for the reader's own script (docs/scale.md, multi-host)
SEPARATORS = {"&&", "||", ";", "|", "&"}

REPO_PATH = r"(vggt3_jax|benchmarks|tests|examples|configs|docs)/[\w./{},-]*"  # a path inline code names
FENCE = re.compile(r"^```([\w+-]*)[ \t]*\n(.*?)^```[ \t]*$", re.M | re.S)


def read(doc: str) -> str:
    with open(os.path.join(ROOT, doc), encoding="utf-8") as f:
        return f.read()


def blocks(doc: str, lang: str | None = None) -> list[tuple[str, str, int]]:
    """(language, text, first line) of every fenced block of a file, in order."""
    text = read(doc)
    found = [(m.group(1), m.group(2), text.count("\n", 0, m.start()) + 1) for m in FENCE.finditer(text)]
    return [b for b in found if lang is None or b[0] == lang]


def prose(doc: str) -> str:
    """The text outside fenced blocks."""
    return FENCE.sub("", read(doc))


def shell_commands(block: str):
    """(line, tokens) of every simple command of a shell block: continuations joined, comments dropped,
    split at && || ; | &, leading VAR=value assignments dropped."""
    for line in block.replace("\\\n", " ").splitlines():
        lex = shlex.shlex(line, posix=True, punctuation_chars=True)
        lex.whitespace_split, lex.commenters = True, "#"
        cmd: list[str] = []
        for token in [*lex, ";"]:
            if token in SEPARATORS:
                while cmd and re.fullmatch(r"[A-Za-z_]\w*=.*", cmd[0]):
                    cmd.pop(0)
                if cmd:
                    yield line.strip(), cmd
                cmd = []
            else:
                cmd.append(token)


class _Parsed(Exception):
    def __init__(self, parser, namespace):
        super().__init__("parsed")
        self.parser, self.namespace = parser, namespace


def parse_only(main, argv: list[str]):
    """Run `main(argv)` until its argument parser has parsed argv: (parser, namespace). Nothing else runs."""
    original = argparse.ArgumentParser.parse_args

    def parse_args(self, args=None, namespace=None):
        raise _Parsed(self, original(self, args, namespace))

    err = io.StringIO()
    with mock.patch.object(argparse.ArgumentParser, "parse_args", parse_args), contextlib.redirect_stderr(err):
        try:
            main(argv)
        except _Parsed as p:
            return p.parser, p.namespace
        except SystemExit as e:
            raise AssertionError(f"the parser rejected it (exit {e.code}): {err.getvalue().strip()}") from None
    raise AssertionError("its main returned without parsing any arguments")


def option_strings(parser: argparse.ArgumentParser) -> set[str]:
    """Every flag of a parser and of its subcommands."""
    out = set()
    for action in parser._actions:
        out.update(action.option_strings)
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out |= option_strings(sub)
    return out


def cli_main(name: str):
    from vggt3_jax.cli import entry

    return importlib.import_module(entry.COMMANDS[PROJECT_CLIS[name]]).main


@functools.cache
def benchmark_main(script: str):
    path = os.path.join(ROOT, script)
    assert os.path.isfile(path), f"{script}: no such benchmark script"
    bench = os.path.dirname(path)
    if bench not in sys.path:  # train_step.py imports forward.py as its neighbour
        sys.path.insert(0, bench)
    spec = importlib.util.spec_from_file_location(f"_docs_{os.path.basename(script)[:-3]}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


@functools.cache
def extras() -> set[str]:
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        return set(tomllib.load(f)["project"]["optional-dependencies"])


def check_command(cmd: list[str]) -> str:
    """'parsed' or 'not run' (by the rule above); an AssertionError says why a command is wrong."""
    prog, args = os.path.basename(cmd[0]), cmd[1:]
    if prog.startswith("python"):
        assert args, "a bare python"
        if args[0] == "-m":
            assert args[1] in NOT_RUN_MODULES, f"python -m {args[1]}: not a module this test knows (NOT_RUN_MODULES)"
            return "not run"
        script, args = args[0], args[1:]
        if script in PROJECT_CLIS:
            main = cli_main(script)
        elif script.startswith("benchmarks/") and script.endswith(".py"):
            main = benchmark_main(script)
        else:
            assert script in USER_SCRIPTS, f"python {script}: not a script of this project (USER_SCRIPTS)"
            return "not run"
    elif prog in PROJECT_CLIS:
        main = cli_main(prog)
    elif prog == "bash":
        assert args and args[0] in NOT_RUN_SCRIPTS, f"bash {' '.join(args)}: not a script this test knows"
        assert os.path.isfile(os.path.join(ROOT, args[0])), f"{args[0]}: no such file"
        return "not run"
    else:
        assert prog in NOT_RUN, f"{prog}: a program this test has no rule for (NOT_RUN)"
        if prog.startswith("pip") and "install" in args:  # the extras it names exist
            for arg in args:
                m = re.fullmatch(r"\.\[([\w,-]+)\]", arg)
                assert m is None or set(m.group(1).split(",")) <= extras(), f"{arg}: no such extra in pyproject.toml"
        return "not run"
    parser, _ = parse_only(main, args)
    known = option_strings(parser)
    flags = [a.split("=", 1)[0] for a in args if a.startswith("-") and not re.fullmatch(r"-[\d.]+", a)]
    unknown = [f for f in flags if f not in known]
    assert not unknown, f"not flags of its parser (abbreviations count as unknown): {unknown}"
    return "parsed"


# ---- fast checks -------------------------------------------------------------------------------------


def test_the_readme_is_a_front_page():
    size = os.path.getsize(README)
    assert size <= README_MAX_BYTES, f"README.md is {size:,} bytes; at most {README_MAX_BYTES:,}: move text to docs/"


def test_the_readme_links_every_docs_page():
    linked = {os.path.normpath(p) for p in re.findall(r"\]\((docs/[^)#\s]+)", prose("README.md"))}
    pages = {d for d in DOCS if d.startswith("docs")}
    assert pages, "no docs/*.md pages"
    assert pages <= linked, f"docs pages the README does not link: {sorted(pages - linked)}"


def _slug(heading: str) -> str:  # GitHub's heading anchors
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(path: str) -> set[str]:
    return {_slug(h) for h in re.findall(r"^#+ (.*)$", prose(os.path.relpath(path, ROOT)), flags=re.M)}


@pytest.mark.parametrize("doc", DOCS)
def test_every_link_resolves(doc):
    text = re.sub(r"`[^`\n]*`", "", prose(doc))  # links, not code that looks like one
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert doc != "README.md" or links, "the README links nothing"
    broken = []
    for link in links:
        if re.match(r"[a-z]+://", link):
            continue
        target, _, anchor = link.partition("#")
        path = os.path.normpath(os.path.join(ROOT, os.path.dirname(doc), target)) if target else os.path.join(ROOT, doc)
        if not os.path.exists(path):
            broken.append(f"{link}: no file {os.path.relpath(path, ROOT)}")
        elif anchor and path.endswith(".md") and anchor not in _anchors(path):
            broken.append(f"{link}: no heading #{anchor} in {os.path.relpath(path, ROOT)}")
    assert not broken, f"{doc}: broken links:\n" + "\n".join(broken)


@pytest.mark.parametrize("doc", DOCS)
def test_the_repository_paths_named_exist(doc):
    """Paths in inline code (`vggt3_jax/ops/ttt.py`, `benchmarks/results/devices.{csv,png}`) exist."""
    missing = []
    for span in re.findall(r"`([^`\n]+)`", prose(doc)):
        for word in span.split():
            if "..." in word or not re.fullmatch(REPO_PATH, word):
                continue
            m = re.fullmatch(r"(.*)\{(.*)\}(.*)", word)
            for path in [m.group(1) + alt + m.group(3) for alt in m.group(2).split(",")] if m else [word]:
                if not os.path.exists(os.path.join(ROOT, path)):
                    missing.append(path)
    assert not missing, f"{doc} names paths that do not exist: {missing}"


@pytest.mark.parametrize("doc", DOCS)
def test_every_block_is_python_bash_or_text(doc):
    langs = {lang for lang, _, _ in blocks(doc)}
    assert langs <= {"python", "bash", ""}, f"{doc}: blocks in {langs - {'python', 'bash', ''}} are checked by nothing"


@pytest.mark.parametrize("doc", DOCS)
def test_bash_blocks_parse(doc):
    """Every command of every bash block: the project's command lines parse their arguments; the rest by rule."""
    failures, parsed = [], 0
    for _, block, line_no in blocks(doc, "bash"):
        for line, cmd in shell_commands(block):
            try:
                parsed += check_command(cmd) == "parsed"
            except AssertionError as e:
                failures.append(f"{doc} (block at line {line_no}): {line}\n    {e}")
    assert not failures, "\n".join(failures)
    if any("infer.py" in b or "eval.py" in b or "train.py" in b for _, b, _ in blocks(doc, "bash")):
        assert parsed, f"{doc}: its command lines were not parsed"


def test_the_command_check_catches_mistakes():
    assert check_command(["python", "infer.py", "photos/", "--checkpoint", "VGGT-1B"]) == "parsed"
    assert check_command(["vggt3-train", "--data", "d", "--workdir", "w", "--steps", "1"]) == "parsed"
    assert check_command(["hf", "download", "facebook/VGGT-1B"]) == "not run"
    for wrong in (["python", "infer.py", "photos/", "--no-such-flag"],  # unknown flag
                  ["python", "infer.py", "photos/", "--overw"],  # an abbreviation argparse would take
                  ["python", "infer.py", "view", "out/", "--ba"],  # a flag of another subcommand
                  ["python", "train.py", "--data", "d"],  # required flags missing
                  ["python", "eval.py", "convert", "nosuchlayout", "a", "b"],  # a bad choice
                  ["python", "benchmarks/scaling.py", "--nope"],
                  ["python", "benchmarks/no_such_benchmark.py"],
                  ["pip", "install", "-e", ".[no_such_extra]"],
                  ["rm", "-rf", "/"]):  # a program without a rule
        with pytest.raises(AssertionError):
            check_command(wrong)


def test_ci_runs_the_readme_install_and_test_commands():
    """.ci/run installs and tests exactly as the README's set-up command for the test suite does."""
    readme = [cmd for _, b, _ in blocks("README.md", "bash") for _, cmd in shell_commands(b)]
    with open(os.path.join(ROOT, ".ci", "run")) as f:
        ci = [cmd for _, cmd in shell_commands(f.read())]

    def install(cmds):
        return [[a for a in c if a != "-q"] for c in cmds if os.path.basename(c[0]) == "pip" and ".[test]" in c]

    def pytest_run(cmds):
        return [c for c in cmds if c[1:3] == ["-m", "pytest"]]

    assert install(readme) and install(readme)[0] in install(ci), (install(readme), install(ci))
    assert pytest_run(readme) and pytest_run(readme)[0] in pytest_run(ci), (pytest_run(readme), pytest_run(ci))


def test_the_shrunk_texts_are_in_the_docs():
    code = [b for d in DOCS for _, b, _ in blocks(d, "python")]
    for text in SHRINK:
        assert any(text in b for b in code), f"the docs no longer hold {text!r}: update SHRINK"


# ---- the python blocks run -----------------------------------------------------------------------------


def _fixtures(folder):
    """What the blocks name: VGGT-1B (tiny, with a track head, as VGGT-1B has one), vgg-ttt, photos/."""
    os.makedirs(folder / "VGGT-1B")
    weights = str(folder / "VGGT-1B" / "model.safetensors")
    sd = load_file(assemble_weights("vggt_tiny", weights))
    sd.update(load_file(fixture_path("vggt_track_tiny", "track_weights.safetensors")))
    save_file(sd, weights)
    snapshot = folder / "hf" / "hub" / "models--facebook--VGGT-1B" / "snapshots" / ("0" * 40)  # the hub's layout
    os.makedirs(snapshot)
    os.makedirs(snapshot.parent.parent / "refs")
    (snapshot.parent.parent / "refs" / "main").write_text("0" * 40)
    os.symlink(weights, snapshot / "model.safetensors")  # load_model("facebook/VGGT-1B"): the same tiny VGGT
    shutil.copytree(os.path.join(ROOT, "vggt3_jax", "demo", "model"), folder / "vgg-ttt")
    shutil.copytree(os.path.join(ROOT, "vggt3_jax", "demo", "example"), folder / "photos")


PYTHON_DOCS = [d for d in DOCS if blocks(d, "python")]


def test_the_readme_has_a_python_example():
    assert "README.md" in PYTHON_DOCS


@pytest.mark.slow
@pytest.mark.parametrize("doc", PYTHON_DOCS)
def test_every_python_block_runs(doc, tmp_path, monkeypatch):
    _fixtures(tmp_path)
    monkeypatch.chdir(tmp_path)
    for var in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))  # Hugging Face ids: this cache only, never a download
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    code = blocks(doc, "python")
    namespace: dict = {}
    ran = []
    for i, (_, block, line_no) in enumerate(code):
        for text, small in SHRINK.items():
            block = block.replace(text, small)
        name = f"{doc} python block {i + 1} (line {line_no})"
        try:
            exec(compile(block, name, "exec"), namespace)
        except Exception as e:  # name the block that broke
            raise AssertionError(f"{name} failed: {type(e).__name__}: {e}\n{block}") from e
        ran.append(i)
    assert ran == list(range(len(code)))
