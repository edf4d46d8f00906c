"""The README and the guides in docs/ say what the code does.

- README.md stays a short guide (at most 400 lines) that names its two commands.
- Every fenced block of README.md and docs/*.md (the guides; the journal in docs/experiments/ is history) has a
  language; shell blocks are never run here, so each is marked as an excerpt (`<!-- excerpt -->` on the line
  before it); every Python block that is not marked so runs, and where the next block is marked
  `<!-- output -->`, prints exactly that block.
- Every relative link in README.md and docs/**/*.md points to a file that exists, and an anchor to a heading
  that exists (GitHub's heading ids).
- The feature buffer's three files work as a package copied into another project (the recipe of README.md).
"""

from __future__ import annotations

import contextlib
import io
import re
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
GUIDES = [README, *sorted((ROOT / "docs").glob("*.md"))]
ALL_DOCS = [README, *sorted((ROOT / "docs").rglob("*.md"))]
SHELL = {"bash", "sh", "shell", "console"}
EXCERPT, OUTPUT = "<!-- excerpt", "<!-- output -->"


@dataclass
class Block:
    path: Path
    line: int  # 1-based line of the opening fence
    lang: str
    code: str
    marker: str  # the nearest non-blank line before the fence

    @property
    def name(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def fenced_blocks(path: Path) -> list[Block]:
    lines = path.read_text().split("\n")
    blocks, i = [], 0
    while i < len(lines):
        if lines[i].startswith("```"):
            lang, start = lines[i][3:].strip(), i
            end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
            marker = next((lines[j].strip() for j in range(start - 1, -1, -1) if lines[j].strip()), "")
            blocks.append(Block(path, start + 1, lang, "\n".join(lines[start + 1:end]) + "\n", marker))
            i = end
        i += 1
    return blocks


def prose(path: Path) -> str:
    """The file without its fenced blocks and inline code spans (links are only looked for there)."""
    text, fence = [], False
    for line in path.read_text().split("\n"):
        if line.startswith("```"):
            fence = not fence
            continue
        text.append("" if fence else line)
    return re.sub(r"`[^`\n]*`", "", "\n".join(text))


def heading_ids(path: Path) -> set[str]:
    """GitHub's ids of a file's headings: lower case, punctuation dropped, spaces to '-', repeats numbered."""
    ids: set[str] = set()
    seen: dict[str, int] = {}
    for line in _headings(path):
        base = re.sub(r"[^\w\- ]", "", line.strip().lower()).replace(" ", "-")
        n = seen.get(base, 0)
        seen[base] = n + 1
        ids.add(base if n == 0 else f"{base}-{n}")
    return ids


def _headings(path: Path) -> list[str]:
    out, fence = [], False
    for line in path.read_text().split("\n"):
        if line.startswith("```"):
            fence = not fence
        elif not fence and re.match(r"#{1,6} ", line):
            out.append(line.lstrip("#").strip())
    return out


def python_blocks() -> list[Block]:
    return [b for path in GUIDES for b in fenced_blocks(path)
            if b.lang == "python" and not b.marker.startswith(EXCERPT)]


def test_readme_is_a_short_guide_with_the_two_commands():
    text = README.read_text()
    assert len(text.split("\n")) - (1 if text.endswith("\n") else 0) <= 400
    assert "make demo" in text and "make test" in text


@pytest.mark.parametrize("path", GUIDES, ids=lambda p: str(p.relative_to(ROOT)))
def test_blocks_have_a_language_and_shell_blocks_are_excerpts(path):
    blocks = fenced_blocks(path)
    assert all(b.lang for b in blocks), [b.name for b in blocks if not b.lang]
    unmarked = [b.name for b in blocks if b.lang in SHELL and not b.marker.startswith(EXCERPT)]
    assert not unmarked, f"shell blocks not marked {EXCERPT} -->: {unmarked}"


@pytest.mark.parametrize("block", python_blocks(), ids=lambda b: b.name)
def test_python_block_runs(block, tmp_path, monkeypatch):
    import continual.strategies as strategies

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(strategies, "STRATEGIES", dict(strategies.STRATEGIES))  # a block may register one
    blocks = fenced_blocks(block.path)
    following = blocks[blocks.index(block) + 1] if blocks.index(block) + 1 < len(blocks) else None
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(block.code, block.name, "exec"), {"__name__": "__docs__"})
    if following is not None and following.marker == OUTPUT:
        assert out.getvalue().strip() == following.code.strip()


def test_relative_links_point_to_existing_files_and_headings():
    bad = []
    for path in ALL_DOCS:
        for target in re.findall(r"!?\[[^\]]*\]\(([^)\s]+)\)", prose(path)):
            if re.match(r"[a-z]+:", target):
                continue
            file, _, anchor = target.partition("#")
            dest = (path.parent / file).resolve() if file else path
            if not dest.exists():
                bad.append(f"{path.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in heading_ids(dest):
                bad.append(f"{path.relative_to(ROOT)}: {target} (no such heading)")
    assert not bad, "\n".join(bad)


def test_feature_buffer_works_copied_into_another_package(tmp_path, monkeypatch):
    package = tmp_path / "my_project" / "cnav_buffer"
    package.mkdir(parents=True)
    for name in ("__init__.py", "cnav_buffer/__init__.py"):
        (tmp_path / "my_project" / name).touch()
    for name in ("feature_buffer.py", "keyframes.py", "lof.py"):
        shutil.copy(ROOT / "continual" / name, package / name)
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in ("continual", "cnav_sapien", "agents"):  # the copy must not reach back into this project
        monkeypatch.setitem(sys.modules, name, None)
    try:
        from my_project.cnav_buffer.feature_buffer import FeatureBuffer
        from my_project.cnav_buffer.keyframes import make_selector

        buffer = FeatureBuffer(max_size=100, selector=make_selector("lof", max_ratio=0.5),
                               generator=torch.Generator().manual_seed(0))
        g = torch.Generator().manual_seed(0)
        buffer.extend(FeatureBuffer.trajectory(
            features=torch.randn(40, 8, generator=g), selection_features=torch.randn(40, 16, generator=g),
            action=torch.zeros(40, dtype=torch.long), no_prev_action=6, category=1, stage=0, traj_id=0))
        assert len(buffer) == 20 and buffer.sample(4).batch_size == torch.Size([4])
    finally:
        for name in [m for m in sys.modules if m == "my_project" or m.startswith("my_project.")]:
            del sys.modules[name]
