"""Scenes sharded over processes by a real balancer: Debian's nginx with the shipped
deploy/nginx/scene-sharding.conf (`hash $request_uri consistent` for HTTP, the
`x-effloc-scene` metadata for gRPC) in front of three `effloc serve --preload none`
processes on one model folder of 60 scenes. Each process loads only its share;
stopping one moves only its scenes."""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import onnx
import pytest
from conftest import BINARY, DEPLOY, FRAME, ROOT, free_port, get, wait_for

SCENES = 60
PROCESSES = 3


def scene_folder(folder: Path) -> list[str]:
    """The tiny fixture under 60 scene names, each with its own translation mean."""
    folder.mkdir()
    names = [f"s{i:02d}" for i in range(SCENES)]
    for i, name in enumerate(names):
        model = onnx.load(str(ROOT / "tests/fixtures/tiny.onnx"))
        for prop in model.metadata_props:
            if prop.key == "effloc.scene":
                prop.value = name
            if prop.key == "effloc.translation_mean":
                prop.value = json.dumps([float(i), 0.0, 0.0])
        onnx.save(model, str(folder / f"{name}.onnx"))
    return names


def nginx_config(work: Path, listen: int, upstreams: list[int], grpc_listen: int, grpc_upstreams: list[int]) -> Path:
    """The shipped file with only its ports (and the pid file's place) changed."""
    text = (DEPLOY / "nginx/scene-sharding.conf").read_text()
    shipped = re.findall(r"server 127\.0\.0\.1:(\d+) ", text)
    assert len(shipped) == len(upstreams) + len(grpc_upstreams), "the shipped file lists three processes, twice"
    for old, new in zip(shipped, upstreams + grpc_upstreams):
        text = text.replace(f"127.0.0.1:{old} ", f"127.0.0.1:{new} ")
    text = text.replace("listen 127.0.0.1:18100;", f"listen 127.0.0.1:{listen};")
    text = text.replace("listen 127.0.0.1:18150 http2;", f"listen 127.0.0.1:{grpc_listen} http2;")
    text = f"pid {work / 'nginx.pid'};\n" + text
    path = work / "nginx.conf"
    path.write_text(text)
    return path


def post(base: str, scene: str) -> dict:
    request = urllib.request.Request(f"{base}/v1/scenes/{scene}/relocalize", data=FRAME.read_bytes(), method="POST",
                                     headers={"Content-Type": "image/jpeg"})
    with urllib.request.urlopen(request, timeout=30) as r:
        assert r.status == 200
        return json.loads(r.read())


def resident(base: str) -> set[str]:
    status, body = get(f"{base}/v1/models")
    assert status == 200
    return {m["scene"] for m in json.loads(body)["models"] if m["state"] == "ready"}


def assert_each_scene_on_one_process(shares: list[set[str]], names: list[str]):
    """The shares are disjoint and cover every scene, about a third each (ketama over 3
    servers: 160 points each; 60 keys)."""
    assert sum(len(share) for share in shares) == SCENES
    assert set().union(*shares) == set(names)
    assert all(8 <= len(share) <= 32 for share in shares), [len(share) for share in shares]


@pytest.fixture
def sharded(tmp_path):
    nginx = shutil.which("nginx") or "/usr/sbin/nginx"
    assert Path(nginx).exists(), "nginx (Debian's package; scripts/setup.sh --test installs it)"
    assert BINARY.is_file(), f"{BINARY}: build it first (scripts/setup.sh)"
    names = scene_folder(tmp_path / "scenes")
    ports = [free_port() for _ in range(PROCESSES)]
    grpc_ports = [free_port() for _ in range(PROCESSES)]
    processes = []
    for port, grpc_port in zip(ports, grpc_ports):
        log = open(tmp_path / f"effloc-{port}.log", "w")
        processes.append(subprocess.Popen(
            [str(BINARY), "serve", "--models", str(tmp_path / "scenes"), "--preload", "none",
             "--addr", f"127.0.0.1:{port}", "--grpc-addr", f"127.0.0.1:{grpc_port}", "--poll-interval-ms", "0"],
            stdout=log, stderr=subprocess.STDOUT))
    bases = [f"http://127.0.0.1:{port}" for port in ports]
    for base, process in zip(bases, processes):
        wait_for(f"{base}/readyz", lambda base=base: get(f"{base}/readyz")[0] == 200, process=process)
    listen, grpc_listen = free_port(), free_port()
    config = nginx_config(tmp_path, listen, ports, grpc_listen, grpc_ports)
    balancer = subprocess.Popen([nginx, "-p", str(tmp_path), "-c", str(config), "-e", "stderr", "-g", "daemon off;"],
                                stdout=open(tmp_path / "nginx.log", "w"), stderr=subprocess.STDOUT)
    front = f"http://127.0.0.1:{listen}"
    try:
        wait_for("nginx", lambda: get(f"{front}/livez")[0] == 200, process=balancer)
        yield names, front, bases, processes, f"127.0.0.1:{grpc_listen}"
    finally:
        balancer.send_signal(signal.SIGQUIT)
        balancer.wait(timeout=30)
        for process in processes:
            if process.poll() is None:
                process.terminate()
                process.wait(timeout=30)


def test_each_process_loads_only_its_share_and_a_leaving_one_moves_only_its_scenes(sharded):
    names, front, bases, processes, _ = sharded
    for name in names:
        answer = post(front, name)
        assert answer["model"]["scene"] == name
    shares = [resident(base) for base in bases]
    print("scenes per process:", [len(share) for share in shares])
    # Every scene loaded once, on one process.
    assert_each_scene_on_one_process(shares, names)

    # A second pass changes nothing: the same scene goes to the same process.
    for name in names:
        post(front, name)
    assert [resident(base) for base in bases] == shares

    # One process leaves: its scenes move to the others; theirs stay where they were.
    processes[2].terminate()
    assert processes[2].wait(timeout=30) == 0
    for name in names:
        answer = post(front, name)
        assert answer["model"]["scene"] == name
    after = [resident(base) for base in bases[:2]]
    print("after one left:", [len(share) for share in after])
    for before, now in zip(shares[:2], after):
        assert before <= now, "a scene moved away from a process that stayed"
        assert now - before <= shares[2], "a process took a scene that was not the leaving one's"
    assert after[0] | after[1] == set(names)


def grpc_stubs(out: Path):
    """proto/effloc.proto's Python messages and stub, compiled by grpcio-tools' protoc."""
    from grpc_tools import protoc

    out.mkdir()
    assert protoc.main(["protoc", f"-I{ROOT / 'proto'}", f"--python_out={out}", f"--grpc_python_out={out}",
                        str(ROOT / "proto/effloc.proto")]) == 0
    sys.path.insert(0, str(out))
    try:
        import effloc_pb2
        import effloc_pb2_grpc
    finally:
        sys.path.remove(str(out))
    return effloc_pb2, effloc_pb2_grpc


def test_grpc_calls_are_sharded_by_their_scene_metadata(sharded, tmp_path):
    import grpc

    names, _, bases, _, grpc_front = sharded
    pb, rpc = grpc_stubs(tmp_path / "pb")
    image = FRAME.read_bytes()
    with grpc.insecure_channel(grpc_front) as channel:
        stub = rpc.RelocalizerStub(channel)

        def relocalize(name: str, header: str | None = None):
            request = pb.RelocalizeRequest(image=image, scene=name, frame_id=name)
            return stub.Relocalize(request, metadata=(("x-effloc-scene", header or name),), timeout=30)

        for name in names:
            answer = relocalize(name)
            assert answer.model.scene == name and answer.frame_id == name
        shares = [resident(base) for base in bases]
        print("scenes per process over gRPC:", [len(share) for share in shares])
        assert_each_scene_on_one_process(shares, names)

        # A camera's stream stays on its scene's process: nothing else loads.
        frames = [pb.RelocalizeRequest(image=image, scene=names[0], frame_id=str(i)) for i in range(6)]
        answers = list(stub.RelocalizeStream(iter(frames), metadata=(("x-effloc-scene", names[0]),), timeout=60))
        assert [a.frame_id for a in answers] == [str(i) for i in range(6)]
        assert all(not a.HasField("error") and a.model.scene == names[0] for a in answers)
        for name in names:
            relocalize(name)
        assert [resident(base) for base in bases] == shares

        # Metadata that names another scene than the message would route one scene's
        # frame to another's process: refused, saying both.
        with pytest.raises(grpc.RpcError) as refused:
            relocalize(names[1], header=names[2])
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        details = refused.value.details()
        assert details.startswith("scene_header:") and f"`{names[1]}`" in details and f"`{names[2]}`" in details
