"""Which code produced a piece of data: the git commit, whether the tree was dirty, a hash of the diff.

    version = capture()                  # the driver, in the repository (runs git once)
    version = code_version(task)         # a worker: the task's, else $RACING_CODE_VERSION, else git

Ray workers run from a copy of the repository without ``.git`` (the runtime env's working_dir),
so they cannot ask git: the driver captures the version once when it plans an experiment, stores
it in the plan and hands it to every task (in the task dict, and as ``$RACING_CODE_VERSION`` in
the runtime env). Every rollout (MCAP ``run`` metadata: ``git_sha``, ``git_dirty``,
``git_diff_sha256``), trial result, checkpoint and benchmark line carries it.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ENV_VAR = "RACING_CODE_VERSION"
REPO_ROOT = Path(__file__).resolve().parents[1]
_UNTRACKED_HASH_LIMIT = 16 << 20  # larger untracked files enter the diff hash by name and size only


@dataclass(frozen=True)
class CodeVersion:
    git_sha: str = ""
    """Short commit id of HEAD ("" when unknown: no git, not a repository)."""
    git_dirty: bool | None = None
    """Uncommitted changes (tracked or untracked files that git does not ignore); None when unknown."""
    git_diff_sha256: str = ""
    """sha256 of ``git diff HEAD --binary`` plus the untracked files ("" when clean or unknown), so two
    dirty runs of one commit can be told apart."""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def metadata(self) -> dict[str, str]:
        """The fields other than ``git_sha`` as MCAP metadata strings (``git_sha`` has its own field)."""
        return {"git_dirty": "" if self.git_dirty is None else str(self.git_dirty).lower(),
                "git_diff_sha256": self.git_diff_sha256}

    def to_json(self) -> str:
        return json.dumps(self.as_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> CodeVersion:
        data = data or {}
        dirty = data.get("git_dirty")
        return cls(git_sha=str(data.get("git_sha") or ""), git_dirty=None if dirty is None else bool(dirty),
                   git_diff_sha256=str(data.get("git_diff_sha256") or ""))

    @property
    def known(self) -> bool:
        return bool(self.git_sha)


def _git(repo: Path, *args: str) -> subprocess.CompletedProcess[bytes] | None:
    try:
        done = subprocess.run(["git", *args], cwd=repo, capture_output=True, check=False, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done if done.returncode == 0 else None


def capture(repo: str | Path | None = None) -> CodeVersion:
    """The code version of the repository at ``repo`` (default: this checkout) by asking git;
    an empty :class:`CodeVersion` where there is no git or no repository."""
    repo = Path(repo) if repo is not None else REPO_ROOT
    head = _git(repo, "rev-parse", "--short", "HEAD")
    if head is None:
        return CodeVersion()
    status = _git(repo, "status", "--porcelain", "--untracked-files=all")
    if status is None:
        return CodeVersion(git_sha=head.stdout.decode().strip())
    dirty = bool(status.stdout.strip())
    digest = ""
    if dirty:
        hasher = hashlib.sha256()
        diff = _git(repo, "diff", "HEAD", "--binary")
        hasher.update(diff.stdout if diff is not None else b"")
        untracked = _git(repo, "ls-files", "--others", "--exclude-standard", "-z")
        for name in sorted((untracked.stdout if untracked is not None else b"").split(b"\0")):
            path = repo / name.decode(errors="surrogateescape")
            if not name or not path.is_file():
                continue
            hasher.update(b"\0untracked\0" + name + b"\0")
            size = path.stat().st_size
            hasher.update(path.read_bytes() if size <= _UNTRACKED_HASH_LIMIT else str(size).encode())
        digest = hasher.hexdigest()
    return CodeVersion(git_sha=head.stdout.decode().strip(), git_dirty=dirty, git_diff_sha256=digest)


@functools.lru_cache(maxsize=1)
def _captured_here() -> CodeVersion:
    return capture()


def code_version(task: dict[str, Any] | None = None) -> CodeVersion:
    """The code version a worker runs: the task's ``code_version`` (from the plan), else
    ``$RACING_CODE_VERSION`` (the runtime env's), else git in this checkout (runs without Ray)."""
    if task and task.get("code_version"):
        return CodeVersion.from_dict(task["code_version"])
    text = os.environ.get(ENV_VAR)
    if text:
        try:
            return CodeVersion.from_dict(json.loads(text))
        except (ValueError, TypeError, AttributeError):
            pass
    return _captured_here()


__all__ = ["ENV_VAR", "CodeVersion", "capture", "code_version"]
