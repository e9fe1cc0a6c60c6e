"""Every config key an error message tells the user to set exists in a recipe config.

The test walks the message of every ``raise``, ``sys.exit``, ``warnings.warn`` and
``parser.error`` in ``tvirl/`` and ``recipes/``, finds the keys it names (``data.split.test_fraction``,
``resume=true``, ``clip_frames=N``) and looks each up in the composed recipe configs: a dotted
key must resolve from the root of one of them, a bare ``key=value`` must be a key somewhere in
one of them (a data config's reader parameter, a group name). Python calls quoted in a message
(``RobosuiteEnv(..., offscreen=True)``) are not config keys and are left out; a config
group (``preset=paper``) counts as a key.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "recipes" / "conf"
DOTTED = re.compile(r"(?<![\w./-])([a-z_][a-z0-9_]*(?:\.[a-z_][a-z0-9_]*)+)(?![\w(/-])")
ASSIGNED = re.compile(r"(?<![\w./-])([a-z_][a-z0-9_]*(?:\.[a-z_][a-z0-9_]*)*)=(?:\{\}|true|false|null|[<\[0-9N]|[a-z])")
PYTHON_CALL = re.compile(r"\b\w+\([^()]*\)")
FILE_NAME = re.compile(r"\.(?:py|pt|txt|json|hdf5|yaml|png|amc|asf|bvh)\b")


def _configs() -> list[dict]:
    """Every recipe's config, composed with each data source and preset (unresolved)."""
    out = []
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        for data in sorted(p.stem for p in (CONF / "data").glob("*.yaml")):
            for preset in (None, *sorted(p.stem for p in (CONF / "preset").glob("*.yaml"))):
                overrides = [f"data={data}"] + ([f"preset={preset}"] if preset else [])
                out.append(OmegaConf.to_container(compose("tvi_offline", overrides=overrides)))
        out.append(OmegaConf.to_container(compose("collect_demos")))
    with initialize_config_dir(config_dir=str(CONF / "hier_ddpg"), version_base="1.3"):
        for data in sorted(p.stem for p in (CONF / "hier_ddpg" / "data").glob("*.yaml")):
            out.append(OmegaConf.to_container(compose("hier_ddpg", overrides=[f"data={data}"])))
    return out


def _all_keys(node: object) -> set[str]:
    if not isinstance(node, dict):
        return set()
    return set(node) | {k for value in node.values() for k in _all_keys(value)}


def _resolves(config: dict, dotted: str) -> bool:
    node: object = config
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def message_texts(source: str) -> list[tuple[int, str]]:
    """(line, text) of every error/warning message in ``source``; formatted values read as ``{}``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Raise) and node.exc is not None:
            target = node.exc
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in ("exit", "warn", "error"):
            target = node
        else:
            continue
        parts = []
        for sub in ast.walk(target):
            if isinstance(sub, ast.JoinedStr):
                parts.append("".join(v.value if isinstance(v, ast.Constant) else "{}" for v in sub.values))
            elif isinstance(sub, ast.Constant) and isinstance(sub.value, str) and not _inside_fstring(sub, target):
                parts.append(sub.value)
        found.append((node.lineno, "".join(parts)))
    return found


def _inside_fstring(const: ast.Constant, root: ast.AST) -> bool:
    return any(isinstance(n, ast.JoinedStr) and const in n.values for n in ast.walk(root))


def named_keys(text: str, top_level: set[str]) -> list[str]:
    """The config keys a message names: dotted keys under a recipe's top-level key, and ``key=``."""
    text = FILE_NAME.sub(" ", PYTHON_CALL.sub(" ", text))
    keys = [k for k in DOTTED.findall(text) if k.split(".")[0] in top_level]
    return keys + [k for k in ASSIGNED.findall(text) if k not in keys]


GROUPS = {p.name for p in CONF.rglob("*") if p.is_dir()}  # data=, preset=, train= choose a file


def unknown_keys(text: str, configs: list[dict]) -> list[str]:
    top_level = {k for c in configs for k in c}
    every_key = {k for c in configs for k in _all_keys(c)} | GROUPS
    bad = []
    for key in named_keys(text, top_level):
        ok = any(_resolves(c, key) for c in configs) if "." in key else key in every_key
        if not ok:
            bad.append(key)
    return bad


@pytest.fixture(scope="module")
def configs() -> list[dict]:
    return _configs()


def test_the_walker_finds_named_keys(configs) -> None:
    """It can fail: a made-up key is reported, real ones are not, Python calls are ignored."""
    text = ("raise data.split.test_fraction, set data.params.nope=1 or model.option_lengthz[0]; pass resume=true, "
            "rebuild=true, bogus_key=false; LowLevelPolicy(use_phase=True); see checkpoint.pt")
    assert unknown_keys(text, configs) == ["data.params.nope", "model.option_lengthz", "bogus_key"]
    assert message_texts('raise ValueError(f"x {y}: pass data.params.clip_frames={n}")') == [
        (1, "x {}: pass data.params.clip_frames={}")]


def test_every_key_named_by_an_error_message_exists(configs) -> None:
    files = sorted([*(ROOT / "tvirl").rglob("*.py"), *(ROOT / "recipes").rglob("*.py")])
    checked, bad = 0, []
    for file in files:
        for line, text in message_texts(file.read_text()):
            checked += bool(named_keys(text, {k for c in configs for k in c}))
            bad += [f"{file.relative_to(ROOT)}:{line}: {key}" for key in unknown_keys(text, configs)]
    assert checked >= 15, f"only {checked} messages name a config key: the walker found too few"
    assert not bad, "error messages name config keys that no recipe config has:\n" + "\n".join(bad)
