"""Static checks of deploy/ that need no container runtime (run by scripts/test.sh).

- Every Dockerfile's COPY/ADD source (those not `--from` a stage) exists in the build context
  (the repository root) and is not excluded by .dockerignore.
- A COPY --from names a stage of the same Dockerfile; every binary the compose services run is
  one the image copies to /usr/local/bin.
- compose.yaml and the Kubernetes manifests parse; each compose build's context and Dockerfile
  exist.
- Every Kubernetes document is valid against Kubernetes' own schemas (kubernetes-validate,
  strict: an unknown field is an error), and every miles binary a container runs accepts its
  arguments (the binary built in target/debug, run with them and `--version`, which clap
  answers only after every flag before it parsed).
- The trainer Job the orchestrator submits with a ConfigMap's `daemon.json` (`miles-orchestrator
  train-job`), checked the same way.

Exits non-zero naming every problem. Usage: python scripts/check_deploy.py [ROOT]
"""

from __future__ import annotations

import fnmatch
import json
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import kubernetes_validate
import yaml


def instructions(dockerfile: Path) -> list[tuple[str, list[str]]]:
    """The Dockerfile's instructions (continuations joined, comments dropped)."""
    out, pending = [], ""
    for raw in dockerfile.read_text().splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line, pending = pending + line, ""
        word, _, rest = line.partition(" ")
        out.append((word.upper(), shlex.split(rest)))
    return out


def ignore_patterns(root: Path) -> list[str]:
    path = root / ".dockerignore"
    if not path.is_file():
        return []
    lines = (line.strip() for line in path.read_text().splitlines())
    return [line.rstrip("/") for line in lines if line and not line.startswith("#")]


def ignored(rel: str, patterns: list[str]) -> str | None:
    """The .dockerignore pattern that excludes `rel` or one of its parent folders."""
    parts = Path(rel).parts
    for i in range(1, len(parts) + 1):
        prefix = "/".join(parts[:i])
        for p in patterns:
            if fnmatch.fnmatch(prefix, p) or (
                p.startswith("**/") and fnmatch.fnmatch(parts[i - 1], p[3:])
            ):
                return p
    return None


def check_dockerfile(root: Path, dockerfile: Path, problems: list[str]) -> set[str]:
    """Checks one Dockerfile; returns the names it copies into /usr/local/bin."""
    patterns = ignore_patterns(root)
    stages: set[str] = set()
    binaries: set[str] = set()
    where = dockerfile.relative_to(root)
    for word, args in instructions(dockerfile):
        if word == "FROM":
            if len(args) >= 3 and args[-2].upper() == "AS":
                stages.add(args[-1])
            continue
        if word not in ("COPY", "ADD"):
            continue
        flags = [a for a in args if a.startswith("--")]
        paths = [a for a in args if not a.startswith("--")]
        *sources, dest = paths
        stage = next((f.split("=", 1)[1] for f in flags if f.startswith("--from=")), None)
        if dest.rstrip("/") == "/usr/local/bin":
            binaries |= {Path(s).name for s in sources}
        if stage is not None:
            if stage not in stages:
                problems.append(f"{where}: COPY --from={stage}: no such stage before it")
            continue
        for src in sources:
            rel = (src[2:] if src.startswith("./") else src).rstrip("/") or "."
            if rel == ".":
                continue
            if not (root / rel).exists():
                problems.append(f"{where}: {word} {src}: not in the build context")
            elif p := ignored(rel, patterns):
                problems.append(f"{where}: {word} {src}: excluded by .dockerignore ({p})")
    return binaries


def main() -> int:
    root = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).resolve().parents[1])
    problems: list[str] = []
    if not (root / ".dockerignore").is_file():
        problems.append(".dockerignore: missing (the whole target/ would be sent as context)")
    binaries: set[str] = set()
    for dockerfile in sorted((root / "deploy").rglob("Dockerfile*")):
        binaries |= check_dockerfile(root, dockerfile, problems)
    for compose in sorted((root / "deploy").rglob("compose*.yaml")):
        doc = yaml.safe_load(compose.read_text())
        for name, service in (doc.get("services") or {}).items():
            build = service.get("build")
            if build:
                context = (compose.parent / build.get("context", ".")).resolve()
                if not (context / build.get("dockerfile", "Dockerfile")).is_file():
                    problems.append(f"{compose.relative_to(root)}: {name}: build's Dockerfile missing")
            command = service.get("command") or []
            if service.get("image") == "miles" and command and command[0] not in binaries:
                problems.append(
                    f"{compose.relative_to(root)}: {name} runs {command[0]}, which the image does not copy"
                )
    checked = 0
    for manifest in sorted((root / "deploy" / "k8s").glob("*.yaml")):
        docs = [d for d in yaml.safe_load_all(manifest.read_text()) if d]
        if not docs or not all("kind" in d for d in docs):
            problems.append(f"{manifest.relative_to(root)}: a document without a kind")
            continue
        for doc in docs:
            checked += check_k8s_document(root, manifest, doc, binaries, problems)
            checked += check_training_job(root, manifest, doc, binaries, problems)
    for p in problems:
        print(f"deploy check: {p}", file=sys.stderr)
    if problems:
        return 1
    print(
        f"deploy check: ok ({len(binaries)} binaries in the image, compose parses, k8s valid "
        f"against Kubernetes {kubernetes_validate.latest_version()}'s schemas, "
        f"{checked} container command lines accepted)"
    )
    return 0


def check_k8s_document(
    root: Path, manifest: Path, doc: dict, binaries: set[str], problems: list[str]
) -> int:
    """Schema-checks one document and runs its containers' miles command lines; returns how
    many command lines it ran."""
    where = f"{manifest.relative_to(root)}: {doc['kind']} {doc.get('metadata', {}).get('name')}"
    try:
        kubernetes_validate.validate(doc, kubernetes_validate.latest_version(), strict=True)
    except kubernetes_validate.ValidationError as e:
        problems.append(f"{where}: {e.message} at {'/'.join(map(str, e.path))}")
    spec = doc.get("spec", {}).get("template", {}).get("spec", {})
    ran = 0
    for c in spec.get("containers", []) + spec.get("initContainers", []):
        line = (c.get("command") or []) + (c.get("args") or [])
        if not line or line[0] not in binaries:
            continue
        exe = root / "target" / "debug" / line[0]
        if not exe.is_file():
            continue
        r = subprocess.run([exe, *line[1:], "--version"], capture_output=True, text=True)
        ran += 1
        if r.returncode != 0:
            problems.append(f"{where}: container {c['name']}: {r.stderr.strip()[:300]}")
    return ran


def check_training_job(
    root: Path, manifest: Path, doc: dict, binaries: set[str], problems: list[str]
) -> int:
    """A ConfigMap holding the orchestrator's daemon.json with a kubernetes train_executor:
    the Job that training submits (printed by `miles-orchestrator train-job` with it), checked
    like any other document."""
    daemon = (doc.get("data") or {}).get("daemon.json") if doc["kind"] == "ConfigMap" else None
    exe = root / "target" / "debug" / "miles-orchestrator"
    if not daemon or '"kubernetes"' not in daemon or not exe.is_file():
        return 0
    with tempfile.NamedTemporaryFile("w", suffix=".json") as f:
        f.write(daemon)
        f.flush()
        r = subprocess.run(
            [exe, "--config", f.name, "--store", "s3://bucket/miles", "train-job"],
            capture_output=True,
            text=True,
        )
    if r.returncode != 0:
        problems.append(f"{manifest.relative_to(root)}: train-job: {r.stderr.strip()[:300]}")
        return 1
    job = json.loads(r.stdout)
    return 1 + check_k8s_document(
        root, manifest.with_name(manifest.name + " (train-job)"), job, binaries, problems
    )


if __name__ == "__main__":
    sys.exit(main())
