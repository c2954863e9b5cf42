"""The Kubernetes manifests: valid against the Kubernetes 1.37 schemas (strict: no
unknown fields) and the Prometheus Operator's CRDs, and consistent with the image and
the service they run."""

import copy
import json
import re
import subprocess

import kubernetes_validate
import pytest
from conftest import BINARY, DEPLOY, ROOT, get, load_yaml

KUBERNETES = DEPLOY / "kubernetes"
VERSION = "1.37.0"
NODE_VALIDATOR = DEPLOY / "tests/node/validate.mjs"
OPERATOR_KINDS = {"ServiceMonitor", "PrometheusRule"}


def manifests() -> dict[str, dict]:
    listed = load_yaml(KUBERNETES / "kustomization.yaml")[0]["resources"]
    out = {}
    for name in listed:
        for document in load_yaml(KUBERNETES / name):
            # A kind's first document by its kind, a further one by kind/name.
            kind = document["kind"]
            out[kind if kind not in out else f"{kind}/{document['metadata']['name']}"] = document
    return out


def validate_operator_kind(document: dict) -> subprocess.CompletedProcess:
    return subprocess.run(["node", str(NODE_VALIDATOR)], input=json.dumps(document), capture_output=True, text=True,
                          cwd=NODE_VALIDATOR.parent)


def test_the_kustomization_lists_every_manifest():
    listed = load_yaml(KUBERNETES / "kustomization.yaml")[0]["resources"]
    present = sorted(p.name for p in KUBERNETES.glob("*.yaml") if p.name != "kustomization.yaml")
    assert sorted(listed) == present


@pytest.mark.parametrize("kind", ["Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget",
                                  "PersistentVolumeClaim", "Secret", "NetworkPolicy", "Ingress",
                                  "Ingress/effloc-grpc"])
def test_manifest_is_valid_against_the_kubernetes_schema(kind):
    kubernetes_validate.validate(manifests()[kind], VERSION, strict=True)


@pytest.mark.parametrize("kind", sorted(OPERATOR_KINDS))
def test_operator_resource_is_valid_against_its_crd(kind):
    run = validate_operator_kind(manifests()[kind])
    assert run.returncode == 0, run.stderr


def test_the_validators_reject_broken_manifests():
    broken = copy.deepcopy(manifests()["Deployment"])
    broken["spec"]["template"]["spec"]["containers"][0]["readinessProbes"] = {}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, VERSION, strict=True)
    broken = copy.deepcopy(manifests()["Service"])
    broken["spec"]["ports"][0]["port"] = "eighty"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, VERSION, strict=True)
    monitor = copy.deepcopy(manifests()["ServiceMonitor"])
    monitor["spec"]["endpoints"][0]["interval"] = "fifteen seconds"
    assert validate_operator_kind(monitor).returncode == 1


def test_the_prometheusrule_is_rules_yml():
    import importlib.util

    spec = importlib.util.spec_from_file_location("to_prometheusrule", DEPLOY / "prometheus/to-prometheusrule.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert (KUBERNETES / "prometheusrule.yaml").read_text() == module.render(), \
        "rerun python3 deploy/prometheus/to-prometheusrule.py"
    assert manifests()["PrometheusRule"]["spec"]["groups"] == \
        load_yaml(DEPLOY / "prometheus/rules.yml")[0]["groups"]


def container():
    return manifests()["Deployment"]["spec"]["template"]["spec"]["containers"][0]


def test_the_deployment_matches_the_image_and_the_service(effloc):
    m = manifests()
    pod = m["Deployment"]["spec"]["template"]["spec"]
    c = container()
    env = {e["name"]: e["value"] for e in c["env"]}
    # Every setting is one `effloc serve` reads.
    help_text = subprocess.run([str(BINARY), "serve", "--help"], capture_output=True, text=True).stdout
    for name in env:
        assert f"[env: {name}=" in help_text, f"{name} is not an effloc serve setting"
    # The image's user.
    dockerfile = (ROOT / "Dockerfile").read_text()
    uid = int(re.search(r"useradd [^\n]*--uid (\d+)", dockerfile).group(1))
    gid = int(re.search(r"groupadd [^\n]*--gid (\d+)", dockerfile).group(1))
    assert (pod["securityContext"]["runAsUser"], pod["securityContext"]["runAsGroup"]) == (uid, gid)
    # Ports: the addresses effloc listens on, named as the Service and ServiceMonitor use them.
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    port_of = lambda name: int(env[name].rsplit(":", 1)[1])  # noqa: E731
    assert ports == {"http": port_of("EFFLOC_ADDR"), "grpc": port_of("EFFLOC_GRPC_ADDR"),
                     "admin": port_of("EFFLOC_ADMIN_ADDR")}
    assert {p["targetPort"] for p in m["Service"]["spec"]["ports"]} == set(ports)
    assert {e["port"] for e in m["ServiceMonitor"]["spec"]["endpoints"]} <= {p["name"] for p in m["Service"]["spec"]["ports"]}
    # Probes hit routes that exist and answer as they should on a ready server.
    for probe in ("startupProbe", "livenessProbe", "readinessProbe"):
        path = c[probe]["httpGet"]["path"]
        assert get(f"{effloc}{path}")[0] == 200, path
        # On the admin listener: public clients cannot take the probes' connection places.
        assert c[probe]["httpGet"]["port"] == "admin", probe
    assert [e["path"] for e in m["ServiceMonitor"]["spec"]["endpoints"]] == ["/metrics"]
    # Shutdown: preStop, then every admitted request answered, within the grace period.
    grace = pod["terminationGracePeriodSeconds"]
    assert grace > c["lifecycle"]["preStop"]["sleep"]["seconds"] + int(env["EFFLOC_REQUEST_TIMEOUT_MS"]) / 1000
    # The model comes from the mounted volume.
    mounts = {v["mountPath"]: v for v in c["volumeMounts"]}
    assert env["EFFLOC_MODELS"] == "/models" and mounts["/models"]["readOnly"]
    assert c["securityContext"]["readOnlyRootFilesystem"] and "/tmp" in mounts
    # The optimised-model cache lives in /tmp (the default folder) and leaves the emptyDir
    # room for two loads in flight writing theirs (each about a 50 MiB full-EffLoc file).
    tmp = next(v for v in pod["volumes"] if v["name"] == mounts["/tmp"]["name"])
    limit_mib = int(tmp["emptyDir"]["sizeLimit"].removesuffix("Mi"))
    assert int(env["EFFLOC_OPTIMIZED_CACHE_BYTES"]) + 2 * (50 << 20) <= limit_mib << 20
    # Selectors select the pods.
    labels = m["Deployment"]["spec"]["template"]["metadata"]["labels"]
    for selector in (m["Service"]["spec"]["selector"], m["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"],
                     m["Deployment"]["spec"]["selector"]["matchLabels"]):
        assert selector.items() <= labels.items()
    assert m["HorizontalPodAutoscaler"]["spec"]["scaleTargetRef"]["name"] == m["Deployment"]["metadata"]["name"]


def test_the_deployment_is_locked_down_by_default(tmp_path):
    """Tokens from the Secret (owner-read), both flags passed, metrics only on the admin
    port, a NetworkPolicy over every port, and the shipped placeholder tokens refused by
    effloc itself, so an unedited Secret cannot go live."""
    m = manifests()
    pod = m["Deployment"]["spec"]["template"]["spec"]
    c = container()
    env = {e["name"]: e["value"] for e in c["env"]}
    volumes = {v["name"]: v for v in pod["volumes"]}
    mounts = {v["name"]: v for v in c["volumeMounts"]}
    secret = m["Secret"]
    tokens = volumes["tokens"]["secret"]
    assert tokens["secretName"] == secret["metadata"]["name"] and tokens["defaultMode"] == 0o400
    assert mounts["tokens"]["readOnly"]
    for flag, key in [("EFFLOC_API_TOKEN_FILE", "api-token"), ("EFFLOC_ADMIN_TOKEN_FILE", "admin-token")]:
        assert env[flag] == f"{mounts['tokens']['mountPath']}/{key}" and key in secret["stringData"], flag
    # Metrics are scraped from the admin port; the public port no longer serves them.
    assert [e["port"] for e in m["ServiceMonitor"]["spec"]["endpoints"]] == ["admin"]
    # Every port of the pod is admitted from somewhere named, nothing else; no egress.
    policy = m["NetworkPolicy"]["spec"]
    assert policy["podSelector"]["matchLabels"].items() <= m["Deployment"]["spec"]["template"]["metadata"]["labels"].items()
    admitted = {p["port"] for rule in policy["ingress"] for p in rule["ports"]}
    assert admitted == {p["name"] for p in c["ports"]}
    assert all(rule.get("from") for rule in policy["ingress"]), "a rule without `from` admits everyone"
    # Each source is pods of a namespace (both selectors in one entry), never a whole namespace.
    assert all(peer.get("podSelector", {}).get("matchLabels") and peer.get("namespaceSelector")
               for rule in policy["ingress"] for peer in rule["from"]), policy["ingress"]
    assert policy["egress"] == [] and set(policy["policyTypes"]) == {"Ingress", "Egress"}
    # The placeholder tokens stop start-up, with a line that says why.
    token = tmp_path / "api-token"
    token.write_text(secret["stringData"]["api-token"])
    run = subprocess.run([str(BINARY), "serve", "--model", str(ROOT / "tests/fixtures/tiny.onnx"),
                          "--api-token-file", str(token), "--addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode != 0 and "the token contains whitespace" in run.stderr, run.stderr


def test_the_ingress_keeps_each_scene_on_one_pod():
    m = manifests()
    ingress, service = m["Ingress"], m["Service"]
    annotations = ingress["metadata"]["annotations"]
    # The scene is in the URI (/v1/scenes/{scene}/relocalize): hashing it keeps a scene on one pod.
    assert annotations["nginx.ingress.kubernetes.io/upstream-hash-by"] == "$request_uri"
    backend = ingress["spec"]["rules"][0]["http"]["paths"][0]["backend"]["service"]
    assert backend["name"] == service["metadata"]["name"]
    assert backend["port"]["name"] in {p["name"] for p in service["spec"]["ports"]}
    # Each pod loads only the scenes hashed to it, on their first request.
    env = {e["name"]: e.get("value") for e in m["Deployment"]["spec"]["template"]["spec"]["containers"][0]["env"]}
    assert env["EFFLOC_PRELOAD"] == "none"
    # The ingress controller is the one the NetworkPolicy admits.
    peer = m["NetworkPolicy"]["spec"]["ingress"][0]["from"][0]
    assert peer["namespaceSelector"]["matchLabels"]["kubernetes.io/metadata.name"] == "ingress-nginx"
    assert peer["podSelector"]["matchLabels"]["app.kubernetes.io/component"] == "controller"
    assert ingress["spec"]["ingressClassName"] == "nginx"


def test_the_grpc_ingress_keeps_each_scene_on_one_pod_by_its_metadata():
    m = manifests()
    ingress, service = m["Ingress/effloc-grpc"], m["Service"]
    annotations = ingress["metadata"]["annotations"]
    # gRPC's path is the method: the scene travels as the x-effloc-scene metadata.
    assert annotations["nginx.ingress.kubernetes.io/upstream-hash-by"] == "$http_x_effloc_scene"
    assert annotations["nginx.ingress.kubernetes.io/backend-protocol"] == "GRPC"
    assert ingress["spec"]["ingressClassName"] == m["Ingress"]["spec"]["ingressClassName"]
    # ingress-nginx speaks HTTP/2 to clients over TLS only: a host and its certificate.
    rule = ingress["spec"]["rules"][0]
    assert rule["host"] in ingress["spec"]["tls"][0]["hosts"] and ingress["spec"]["tls"][0]["secretName"]
    path = rule["http"]["paths"][0]
    assert path["path"] == "/effloc.v1.Relocalizer/"
    assert (ROOT / "proto/effloc.proto").read_text().count("service Relocalizer {") == 1
    port = next(p for p in service["spec"]["ports"] if p["name"] == path["backend"]["service"]["port"]["name"])
    assert port["appProtocol"] == "kubernetes.io/h2c" and path["backend"]["service"]["name"] == service["metadata"]["name"]
