#!/usr/bin/env python3
"""Prove the Dockerfile's runtime stage without a container engine.

    sudo python3 deploy/runtime-check.py [--mirror URL] [--keep DIR]

Reads the Dockerfile's last stage and builds it by hand: debootstraps the Debian
suite its FROM names (minbase), runs its RUN commands in that root with /bin/sh -c as
a build would, copies what its COPY lines copy (`--from=build /src/...` is this
checkout after scripts/setup.sh, the build stage's WORKDIR /src; other sources are
the build context with ARG defaults), then starts its ENTRYPOINT + CMD with its ENV,
as its USER, in a private mount namespace where the root is read-only (as
deploy/kubernetes runs it) with a tmpfs on /tmp. Then it checks what a user would:
/readyz turns 200, a frame is relocalized, /metrics counts it, the HEALTHCHECK
command passes inside the root, the process runs as the image's user, and SIGTERM
ends it with status 0. Prints each step's time. Needs root (debootstrap, chroot,
mount) and debootstrap; only the listen addresses are changed (to free loopback
ports).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import tarfile
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FRAME = ROOT / "tests/fixtures/street_640x480_q90.jpg"
SUITES = {"bookworm", "trixie", "bullseye"}


class CheckFailed(Exception):
    pass


@dataclass
class Stage:
    base: str
    args: dict[str, str] = field(default_factory=dict)
    runs: list[str] = field(default_factory=list)
    copies: list[tuple[str | None, str, str]] = field(default_factory=list)  # (from, source, destination)
    env: dict[str, str] = field(default_factory=dict)
    user: str = "root"
    healthcheck: list[str] | None = None
    entrypoint: list[str] = field(default_factory=list)
    cmd: list[str] = field(default_factory=list)


def instructions(dockerfile: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    out, pending = [], ""
    for line in dockerfile.read_text().splitlines():
        if not pending and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        whole = (pending + line).strip()
        pending = ""
        word, _, rest = whole.partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def exec_form(text: str) -> list[str]:
    return json.loads(text) if text.startswith("[") else ["/bin/sh", "-c", text]


def runtime_stage(dockerfile: Path) -> Stage:
    stages: list[Stage] = []
    for word, rest in instructions(dockerfile):
        if word == "FROM":
            stages.append(Stage(base=rest.split()[0]))
        elif not stages:
            continue
        stage = stages[-1]
        if word == "ARG":
            name, _, default = rest.partition("=")
            stage.args[name] = default
        elif word == "RUN":
            stage.runs.append(rest)
        elif word == "COPY":
            parts = shlex.split(rest)
            source_stage = None
            while parts[0].startswith("--"):
                flag = parts.pop(0)
                if flag.startswith("--from="):
                    source_stage = flag.removeprefix("--from=")
            *sources, destination = parts
            for source in sources:
                source = re.sub(r"\$\{?(\w+)\}?", lambda m: stage.args.get(m.group(1), ""), source)
                stage.copies.append((source_stage, source, destination))
        elif word == "ENV":
            for pair in shlex.split(rest):
                key, _, value = pair.partition("=")
                stage.env[key] = value
        elif word == "USER":
            stage.user = rest
        elif word == "HEALTHCHECK":
            stage.healthcheck = exec_form(rest.split(" CMD ", 1)[1]) if " CMD " in rest else None
        elif word == "ENTRYPOINT":
            stage.entrypoint = exec_form(rest)
        elif word == "CMD":
            stage.cmd = exec_form(rest)
    if not stages:
        raise CheckFailed(f"{dockerfile}: no FROM")
    return stages[-1]


def suite_of(base: str) -> str:
    name, _, tag = base.partition(":")
    suite = tag.split("-")[0]
    if name != "debian" or suite not in SUITES:
        raise CheckFailed(f"runtime stage FROM {base}: only debian:<suite>[-slim] can be debootstrapped here")
    return suite


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def step(name: str, started: float) -> float:
    now = time.monotonic()
    print(f"[runtime-check] {name}: {now - started:.1f} s", file=sys.stderr, flush=True)
    return now


def build_root(stage: Stage, rootfs: Path, mirror: str, cache: Path) -> None:
    """debootstrap + the stage's RUN commands, cached as a tarball keyed by both."""
    key = hashlib.sha256(json.dumps([stage.base, stage.runs, mirror]).encode()).hexdigest()[:16]
    tarball = cache / f"rootfs-{suite_of(stage.base)}-{key}.tar"
    if tarball.is_file():
        with tarfile.open(tarball) as tar:
            tar.extractall(rootfs, filter="fully_trusted")
        return
    started = time.monotonic()
    subprocess.run(["debootstrap", "--variant=minbase", suite_of(stage.base), str(rootfs), mirror], check=True,
                   stdout=subprocess.DEVNULL)
    started = step(f"debootstrap --variant=minbase {suite_of(stage.base)}", started)
    # The RUN steps reach the package mirror as this host does (a build would use the
    # builder's network): its resolver and apt settings, removed again afterwards.
    added = []
    for host_file in [Path("/etc/resolv.conf"), *sorted(Path("/etc/apt/apt.conf.d").glob("*"))]:
        target = rootfs / str(host_file).lstrip("/")
        if host_file.is_file() and not target.exists():
            shutil.copy2(host_file, target)
            added.append(target)
    root = shlex.quote(str(rootfs))
    for command in stage.runs:
        in_namespace(f"mount -t proc proc {root}/proc && mount -t devpts devpts {root}/dev/pts && "
                     f"DEBIAN_FRONTEND=noninteractive exec chroot {root} /bin/sh -c {shlex.quote(command)}")
    for target in added:
        target.unlink()
    step("the stage's RUN commands", started)
    cache.mkdir(parents=True, exist_ok=True)
    partial = tarball.with_suffix(".partial")
    with tarfile.open(partial, "w") as tar:
        tar.add(rootfs, arcname=".")
    os.replace(partial, tarball)


def in_namespace(script: str) -> None:
    """Run `script` in a private mount namespace (its mounts vanish with it)."""
    subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c", script], check=True,
                   stdout=subprocess.DEVNULL)


def copy_files(stage: Stage, rootfs: Path) -> list[str]:
    copied = []
    for source_stage, source, destination in stage.copies:
        if source_stage is not None:
            if not source.startswith("/src/"):
                raise CheckFailed(f"COPY --from={source_stage} {source}: expected a path under the build stage's /src")
            path = ROOT / source.removeprefix("/src/")
        else:
            path = ROOT / source
        if not path.is_file():
            raise CheckFailed(f"{path}: what the runtime stage copies is missing (run scripts/setup.sh first)")
        target = rootfs / destination.lstrip("/")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, target)
        copied.append(f"{path.relative_to(ROOT)} -> {destination}")
    return copied


def user_ids(rootfs: Path, user: str) -> tuple[int, int]:
    for line in (rootfs / "etc/passwd").read_text().splitlines():
        fields = line.split(":")
        if fields[0] == user or fields[2] == user:
            return int(fields[2]), int(fields[3])
    raise CheckFailed(f"USER {user}: not in the root's /etc/passwd (the RUN commands should create it)")


def http(url: str, data: bytes | None = None, content_type: str | None = None) -> tuple[int, bytes]:
    request = urllib.request.Request(url, data=data, method="POST" if data is not None else "GET")
    if content_type:
        request.add_header("Content-Type", content_type)
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def serve_and_check(stage: Stage, rootfs: Path) -> dict:
    uid, gid = user_ids(rootfs, stage.user)
    port, grpc_port = free_port(), free_port()
    env = {"PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin", **stage.env,
           "EFFLOC_ADDR": f"127.0.0.1:{port}", "EFFLOC_GRPC_ADDR": f"127.0.0.1:{grpc_port}"}
    command = [*stage.entrypoint, *stage.cmd]
    root = shlex.quote(str(rootfs))
    script = (f"mount --bind {root} {root} && mount -o remount,bind,ro {root} && "
              f"mount -t proc proc {root}/proc && mount -t tmpfs -o size=256m tmpfs {root}/tmp && "
              f"exec chroot --userspec={uid}:{gid} --groups={gid} {root} /usr/bin/env -i "
              + " ".join(shlex.quote(f"{k}={v}") for k, v in env.items()) + " "
              + " ".join(shlex.quote(c) for c in command))
    started = time.monotonic()
    log = tempfile.TemporaryFile()
    process = subprocess.Popen(["unshare", "--mount", "--propagation", "private", "sh", "-c", script],
                               stdout=log, stderr=subprocess.STDOUT)
    result = {"uid": uid, "gid": gid, "command": command}
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            if process.poll() is not None:
                log.seek(0)
                raise CheckFailed(f"effloc exited with {process.returncode} before /readyz: "
                                  f"{log.read().decode(errors='replace')[-2000:]}")
            try:
                if http(f"{base}/readyz")[0] == 200:
                    break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise CheckFailed("/readyz did not turn 200 within 60 s")
            time.sleep(0.05)
        result["ready_seconds"] = round(time.monotonic() - started, 2)
        status_line = (Path(f"/proc/{process.pid}/status").read_text())
        real_uid = int(re.search(r"^Uid:\s+(\d+)", status_line, re.M).group(1))
        if real_uid != uid or real_uid == 0:
            raise CheckFailed(f"effloc runs as uid {real_uid}, the image's user is {uid}")
        status, body = http(f"{base}/v1/relocalize", FRAME.read_bytes(), "image/jpeg")
        answer = json.loads(body)
        if status != 200 or len(answer.get("position", [])) != 3 or set(answer.get("orientation", {})) != set("wxyz"):
            raise CheckFailed(f"relocalize answered {status}: {body[:300]!r}")
        result["position"], result["model"] = answer["position"], answer["model"]
        status, metrics = http(f"{base}/metrics")
        scene = re.escape(answer["model"]["scene"])
        counted = re.search(rf'^effloc_requests_total\{{endpoint="/v1/relocalize",protocol="http",scene="{scene}",status="200"\}} 1$',
                            metrics.decode(), re.M)
        if status != 200 or not counted:
            raise CheckFailed("/metrics does not count the relocalization")
        if stage.healthcheck:
            # The HEALTHCHECK runs inside the container, with its tools, as its user.
            check = [c.replace("127.0.0.1:8080", f"127.0.0.1:{port}") for c in stage.healthcheck]
            probe = subprocess.run(["chroot", f"--userspec={uid}:{gid}", str(rootfs), *check], capture_output=True)
            if probe.returncode != 0:
                raise CheckFailed(f"HEALTHCHECK {check} failed: {probe.stderr.decode()[-300:]}")
            result["healthcheck"] = stage.healthcheck
        # HTTP clients in the image: whoever gets a shell in it finds none to use.
        result["http_clients"] = sorted(tool for tool in ("curl", "wget", "nc", "python3")
                                        if any((rootfs / d / tool).exists() for d in ("usr/bin", "bin", "usr/local/bin")))
        # The root as effloc sees it (mount point "/" in its own namespace) is read-only.
        mounts = [line.split() for line in Path(f"/proc/{process.pid}/mountinfo").read_text().splitlines()]
        root_options = [m[5].split(",") for m in mounts if m[4] == "/"][-1]
        if "ro" not in root_options:
            raise CheckFailed(f"the root is mounted {','.join(root_options)}, not read-only")
        result["root_mount"] = ",".join(root_options)
        process.terminate()
        code = process.wait(timeout=30)
        if code != 0:
            raise CheckFailed(f"effloc exited with {code} on SIGTERM")
        result["exit_code"] = code
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dockerfile", type=Path, default=ROOT / "Dockerfile")
    parser.add_argument("--mirror", default=os.environ.get("DEBIAN_MIRROR", "http://deb.debian.org/debian"))
    parser.add_argument("--cache", type=Path, default=ROOT / ".cache/runtime-check",
                        help="where the built root is kept as a tarball (keyed by FROM and RUN)")
    parser.add_argument("--keep", type=Path, help="build the root here and keep it (default: a temporary folder)")
    args = parser.parse_args(argv)
    if os.geteuid() != 0:
        print("runtime-check: needs root (debootstrap, chroot, mount)", file=sys.stderr)
        return 2
    if not shutil.which("debootstrap"):
        print("runtime-check: needs debootstrap (apt-get install debootstrap)", file=sys.stderr)
        return 2
    begun = time.monotonic()
    try:
        stage = runtime_stage(args.dockerfile)
        with tempfile.TemporaryDirectory(prefix="effloc-rootfs-") as temporary:
            rootfs = args.keep or Path(temporary) / "root"
            rootfs.mkdir(parents=True, exist_ok=True)
            started = time.monotonic()
            build_root(stage, rootfs, args.mirror, args.cache)
            started = step("root filesystem", started)
            copied = copy_files(stage, rootfs)
            started = step("COPY " + "; ".join(copied), started)
            result = serve_and_check(stage, rootfs)
            step(f"served from the read-only root as uid {result['uid']}: ready in {result['ready_seconds']} s, "
                 f"one frame relocalized, /metrics, HEALTHCHECK, SIGTERM -> exit 0", started)
            result["copied"] = copied
            result["root_mib"] = round(sum(p.stat().st_size for p in rootfs.rglob("*") if p.is_file()
                                           and not p.is_symlink()) / 2**20, 1)
    except (CheckFailed, subprocess.CalledProcessError) as e:
        print(f"runtime-check: FAILED: {e}", file=sys.stderr)
        return 1
    result["total_seconds"] = round(time.monotonic() - begun, 1)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
