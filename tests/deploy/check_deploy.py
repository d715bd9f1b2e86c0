"""Offline checks of everything in deploy/ (run through tests/deploy/run.sh).

- The Kustomize renderings (base, dev, prod, load-test; rendered by run.sh
  with the real kustomize) are validated object by object against the
  Kubernetes JSON schemas in strict mode (kubernetes-validate), for every
  version in --k8s-versions, and a deliberately broken object must fail the
  same validation (so strict mode is on). Then what the schemas cannot know:
  native gRPC probes, requests and limits, the securityContext, the headless
  Service, names that refer to objects of the rendering, ports that agree,
  flags and environment variables that `picket-service serve --help` knows.
- envoy.yaml: ring hash or maglev, hash policy on x-swarm-id, HTTP/2
  upstream, STRICT_DNS on the headless Service's name and gRPC port; then
  parsed as Envoy's v3 Bootstrap message (envoy-data-plane).
- The systemd unit: parsed; the hardening keys and the restart policy.
- The Dockerfile: parsed by BuildKit's parser; stages, every COPY source exists in the repository
  and survives Dockerfile.dockerignore, the cargo build names the
  workspace's binaries, non-root USER, HEALTHCHECK through grpc.health.v1.
- The Foxglove layout: panels, topics and message paths that the recorder
  (wire/src/log.rs and its .proto files) really writes.

Every failed check is collected and printed; the exit status is 1 if any failed.
"""

import argparse
import copy
import json
import re
import sys
import tomllib
from pathlib import Path

import dockerfile
import kubernetes_validate
import yaml

FAILURES = []
PASSED = [0]


def check(cond, what):
    if cond:
        PASSED[0] += 1
    else:
        FAILURES.append(what)
        print(f"FAIL {what}")
    return cond


def load_docs(path):
    with open(path) as f:
        return [d for d in yaml.safe_load_all(f) if d is not None]


# ---------------------------------------------------------------- Kubernetes


def validate_schemas(name, docs, versions):
    for doc in docs:
        for v in versions:
            try:
                kubernetes_validate.validate(doc, v, strict=True)
                PASSED[0] += 1
            except Exception as e:  # ValidationError, SchemaNotFoundError, ...
                what = f"{name}: {doc.get('kind')}/{doc.get('metadata', {}).get('name')} against {v}: {e}"
                FAILURES.append(what)
                print(f"FAIL {what}")
    print(f"{name}: {len(docs)} objects validated (strict) against {', '.join(versions)}")


def strict_mode_is_on(docs, versions):
    """A Deployment with an unknown field must fail: proof that validation is strict."""
    dep = next(d for d in docs if d["kind"] == "Deployment")
    bad = copy.deepcopy(dep)
    bad["spec"]["template"]["spec"]["containers"][0]["livenessProbe"]["grpc"]["serviceName"] = "x"
    for v in versions:
        try:
            kubernetes_validate.validate(bad, v, strict=True)
            check(False, f"strict validation against {v} accepted an unknown field")
        except kubernetes_validate.ValidationError:
            PASSED[0] += 1


def by_kind(docs):
    out = {}
    for d in docs:
        out.setdefault(d["kind"], {})[d["metadata"]["name"]] = d
    return out


def pod_specs(docs):
    for d in docs:
        if d["kind"] in ("Deployment", "Job"):
            yield d, d["spec"]["template"]["spec"]


def check_pod_hardening(name, docs):
    for d, spec in pod_specs(docs):
        n = f"{name}: {d['kind']}/{d['metadata']['name']}"
        psc = spec.get("securityContext", {})
        check(psc.get("runAsNonRoot") is True, f"{n}: pod runAsNonRoot")
        check(isinstance(psc.get("runAsUser"), int) and psc["runAsUser"] > 0, f"{n}: pod runAsUser non-zero")
        check(psc.get("seccompProfile", {}).get("type") == "RuntimeDefault", f"{n}: seccomp RuntimeDefault")
        check(spec.get("automountServiceAccountToken") is False, f"{n}: no service account token")
        for c in spec["containers"]:
            cn = f"{n} container {c['name']}"
            sc = c.get("securityContext", {})
            check(sc.get("allowPrivilegeEscalation") is False, f"{cn}: allowPrivilegeEscalation false")
            check(sc.get("readOnlyRootFilesystem") is True, f"{cn}: readOnlyRootFilesystem")
            check(sc.get("capabilities", {}).get("drop") == ["ALL"], f"{cn}: capabilities drop ALL")
            res = c.get("resources", {})
            for kind in ("requests", "limits"):
                for r in ("cpu", "memory"):
                    check(r in res.get(kind, {}), f"{cn}: resources.{kind}.{r}")


def check_references(name, docs):
    """Every ConfigMap, Secret and PVC a pod mounts is in the rendering."""
    kinds = by_kind(docs)
    for d, spec in pod_specs(docs):
        n = f"{name}: {d['kind']}/{d['metadata']['name']}"
        for vol in spec.get("volumes", []):
            if "configMap" in vol:
                check(vol["configMap"]["name"] in kinds.get("ConfigMap", {}), f"{n}: ConfigMap {vol['configMap']['name']} rendered")
            if "secret" in vol:
                check(vol["secret"]["secretName"] in kinds.get("Secret", {}), f"{n}: Secret {vol['secret']['secretName']} rendered")
            if "persistentVolumeClaim" in vol:
                claim = vol["persistentVolumeClaim"]["claimName"]
                check(claim in kinds.get("PersistentVolumeClaim", {}), f"{n}: PVC {claim} rendered")
        names = {v["name"] for v in spec.get("volumes", [])}
        for c in spec["containers"]:
            for m in c.get("volumeMounts", []):
                check(m["name"] in names, f"{n}: volumeMount {m['name']} has a volume")


def env_of(container):
    return {e["name"]: e.get("value") for e in container.get("env", [])}


def mount_for(container, path):
    """The volumeMount whose mountPath holds `path`."""
    for m in container.get("volumeMounts", []):
        if path == m["mountPath"] or path.startswith(m["mountPath"].rstrip("/") + "/"):
            return m
    return None


def volume(spec, name):
    return next((v for v in spec.get("volumes", []) if v["name"] == name), None)


def serve_help_names(help_text):
    flags = set(re.findall(r"(--[a-z][a-z0-9-]*)", help_text))
    envs = set(re.findall(r"env: (PICKET_[A-Z0-9_]+)", help_text))
    return flags, envs


# The admin issue's names, fixed for both sides (deploy/README.md says which
# of them the binary already knows).
ADMIN_ENVS = {"PICKET_ADMIN_LISTEN", "PICKET_ADMIN_TOKEN_FILE"}
ADMIN_PORT = 50052
POLICY_PORT = 50051
HEALTH_SERVICE = "picket.policy.v1.PolicyService"


def check_policy_objects(name, docs, help_text, with_secret):
    kinds = by_kind(docs)
    flags, envs = serve_help_names(help_text)
    dep = kinds.get("Deployment", {}).get("picket-policy")
    if not check(dep is not None, f"{name}: Deployment picket-policy"):
        return
    spec = dep["spec"]["template"]["spec"]
    c = next(c for c in spec["containers"] if c["name"] == "picket-service")
    cmd = c["command"] + c.get("args", [])
    check(cmd[:2] == ["picket-service", "serve"], f"{name}: policy runs picket-service serve")
    for arg in cmd[2:]:
        if arg.startswith("--"):
            check(arg.split("=")[0] in flags, f"{name}: flag {arg} is one `serve --help` lists")
    env = env_of(c)
    for k in env:
        if k.startswith("PICKET_"):
            check(k in envs or k in ADMIN_ENVS, f"{name}: env {k} is one `serve --help` lists (or the admin issue's)")
    check(env.get("PICKET_ADMIN_LISTEN") == f"0.0.0.0:{ADMIN_PORT}", f"{name}: admin listener on {ADMIN_PORT}")
    token_file = env.get("PICKET_ADMIN_TOKEN_FILE", "")
    m = mount_for(c, token_file)
    if check(m is not None, f"{name}: PICKET_ADMIN_TOKEN_FILE {token_file} is on a mounted volume"):
        v = volume(spec, m["name"])
        check(v is not None and "secret" in v, f"{name}: the admin token comes from a Secret")
        if v is not None and "secret" in v:
            key = token_file[len(m["mountPath"].rstrip("/")) + 1:]
            secret = kinds.get("Secret", {}).get(v["secret"]["secretName"])
            if with_secret and check(secret is not None, f"{name}: admin token Secret rendered"):
                data = {**secret.get("data", {}), **secret.get("stringData", {})}
                check(key in data, f"{name}: Secret has the key {key} the token file names")
            mode = v["secret"].get("defaultMode", 0o644)
            check(mode & 0o004 == 0, f"{name}: admin token not world-readable (mode {mode:o})")
            check(mode & 0o040 != 0 or spec["securityContext"].get("runAsUser") == 0,
                  f"{name}: admin token readable by the pod's fsGroup (mode {mode:o})")
    config_arg = cmd[cmd.index("--config") + 1] if "--config" in cmd else None
    if check(config_arg is not None, f"{name}: --config given"):
        m = mount_for(c, config_arg)
        if check(m is not None, f"{name}: --config {config_arg} is on a mounted volume"):
            v = volume(spec, m["name"])
            check(v is not None and "configMap" in v, f"{name}: config from a ConfigMap")
            if v is not None and "configMap" in v and v["configMap"]["name"] in kinds.get("ConfigMap", {}):
                cm = kinds["ConfigMap"][v["configMap"]["name"]]
                key = config_arg[len(m["mountPath"].rstrip("/")) + 1:]
                check(key in cm.get("data", {}), f"{name}: ConfigMap has {key}")
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    check(ports.get("grpc") == POLICY_PORT and ports.get("admin") == ADMIN_PORT, f"{name}: container ports grpc {POLICY_PORT}, admin {ADMIN_PORT}")
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        p = c.get(probe, {})
        check("grpc" in p and p["grpc"].get("port") == POLICY_PORT, f"{name}: {probe} is a native gRPC probe on {POLICY_PORT}")
    check(c.get("readinessProbe", {}).get("grpc", {}).get("service") == HEALTH_SERVICE,
          f"{name}: readiness asks grpc.health.v1 for {HEALTH_SERVICE}")
    check(dep["spec"]["strategy"]["rollingUpdate"].get("maxUnavailable") == 0, f"{name}: rolling update keeps every pod until its successor is ready")

    svc = kinds.get("Service", {}).get("picket-policy")
    if check(svc is not None, f"{name}: Service picket-policy"):
        check(svc["spec"].get("clusterIP") == "None", f"{name}: picket-policy is headless")
        sp = {p["name"]: p["port"] for p in svc["spec"]["ports"]}
        check(sp.get("grpc") == POLICY_PORT and sp.get("admin") == ADMIN_PORT, f"{name}: headless Service ports")
        sel = svc["spec"]["selector"]
        labels = dep["spec"]["template"]["metadata"]["labels"]
        check(all(labels.get(k) == v for k, v in sel.items()), f"{name}: headless Service selects the policy pods")

    hpa = kinds.get("HorizontalPodAutoscaler", {}).get("picket-policy")
    if check(hpa is not None, f"{name}: HPA picket-policy"):
        check(hpa["spec"]["scaleTargetRef"]["name"] == "picket-policy", f"{name}: HPA targets picket-policy")
        check(hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"], f"{name}: HPA min <= max")
    pdb = kinds.get("PodDisruptionBudget", {}).get("picket-policy")
    if check(pdb is not None, f"{name}: PDB picket-policy"):
        labels = dep["spec"]["template"]["metadata"]["labels"]
        sel = pdb["spec"]["selector"]["matchLabels"]
        check(all(labels.get(k) == v for k, v in sel.items()), f"{name}: PDB selects the policy pods")

    netpol = kinds.get("NetworkPolicy", {}).get("picket-policy")
    if check(netpol is not None, f"{name}: NetworkPolicy picket-policy"):
        labels = dep["spec"]["template"]["metadata"]["labels"]
        sel = netpol["spec"]["podSelector"]["matchLabels"]
        check(all(labels.get(k) == v for k, v in sel.items()), f"{name}: NetworkPolicy selects the policy pods")
        allowed = {}
        for rule in netpol["spec"]["ingress"]:
            srcs = [f["podSelector"]["matchLabels"].get("app.kubernetes.io/name") for f in rule.get("from", [])] or ["*"]
            for p in rule["ports"]:
                allowed.setdefault(p["port"], set()).update(srcs)
        named = {p["name"] for p in c["ports"]}
        check(set(allowed) <= named, f"{name}: NetworkPolicy names container ports ({sorted(allowed)})")
        check(allowed.get("grpc") == {"picket-router"}, f"{name}: only the routers reach the policy port")
        check(allowed.get("admin") == {"picket-trainer"}, f"{name}: only the trainer reaches the admin port")

    # Envoy: the router Deployment mounts envoy.yaml; its ports match.
    router = kinds.get("Deployment", {}).get("picket-router")
    if check(router is not None, f"{name}: Deployment picket-router"):
        rspec = router["spec"]["template"]["spec"]
        rc = rspec["containers"][0]
        args = rc.get("args", [])
        cfg_path = args[args.index("--config-path") + 1] if "--config-path" in args else ""
        m = mount_for(rc, cfg_path)
        if check(m is not None, f"{name}: envoy --config-path {cfg_path} is mounted"):
            v = volume(rspec, m["name"])
            cm = kinds.get("ConfigMap", {}).get(v["configMap"]["name"]) if v and "configMap" in v else None
            key = cfg_path[len(m["mountPath"].rstrip("/")) + 1:]
            if check(cm is not None and key in cm.get("data", {}), f"{name}: envoy config in a rendered ConfigMap"):
                check_envoy(f"{name}: envoy.yaml", yaml.safe_load(cm["data"][key]), svc, rc)
    rsvc = kinds.get("Service", {}).get("picket-router")
    if check(rsvc is not None, f"{name}: Service picket-router"):
        check(rsvc["spec"]["ports"][0]["port"] == POLICY_PORT, f"{name}: clients call picket-router:{POLICY_PORT}")

    # Trainer: PVC, and it pushes to every policy pod's admin port.
    tr = kinds.get("Deployment", {}).get("picket-trainer")
    if check(tr is not None, f"{name}: Deployment picket-trainer"):
        tspec = tr["spec"]["template"]["spec"]
        tc = tspec["containers"][0]
        targs = tc["command"] + tc.get("args", [])
        check(targs[0] == "trainer", f"{name}: trainer container runs trainer")
        if check("--push" in targs and "--push-token-file" in targs, f"{name}: trainer has --push and --push-token-file"):
            url = targs[targs.index("--push") + 1]
            check(url == f"http://picket-policy:{ADMIN_PORT}", f"{name}: trainer pushes to the headless Service's admin port ({url})")
            tok = targs[targs.index("--push-token-file") + 1]
            m = mount_for(tc, tok)
            v = volume(tspec, m["name"]) if m else None
            pol_v = volume(spec, "admin-token")
            check(v is not None and "secret" in v and pol_v is not None
                  and v["secret"]["secretName"] == pol_v["secret"]["secretName"],
                  f"{name}: trainer reads the same admin token Secret as the service")
        check(any("persistentVolumeClaim" in v for v in tspec["volumes"]), f"{name}: trainer has a PVC")
        check(tr["spec"]["strategy"]["type"] == "Recreate", f"{name}: trainer Recreate (ReadWriteOnce volume)")


def check_envoy(name, cfg, headless_svc, router_container):
    listeners = {l["name"]: l for l in cfg["static_resources"]["listeners"]}
    clusters = {c["name"]: c for c in cfg["static_resources"]["clusters"]}
    ing = listeners.get("grpc_ingress")
    if not check(ing is not None, f"{name}: listener grpc_ingress"):
        return
    hcm = ing["filter_chains"][0]["filters"][0]
    check(hcm["name"] == "envoy.filters.network.http_connection_manager", f"{name}: HTTP connection manager")
    tc = hcm["typed_config"]
    check(tc["@type"].endswith("http_connection_manager.v3.HttpConnectionManager"), f"{name}: HCM v3 type")
    routes = [r for vh in tc["route_config"]["virtual_hosts"] for r in vh["routes"]]
    check(len(routes) > 0, f"{name}: routes")
    for r in routes:
        rt = r.get("route", {})
        hp = rt.get("hash_policy", [])
        check(any(h.get("header", {}).get("header_name") == "x-swarm-id" for h in hp),
              f"{name}: route {r['match']} hashes on the x-swarm-id header")
        check(rt.get("timeout") in ("0s", 0), f"{name}: route timeout off (ActStream)")
        cl = clusters.get(rt.get("cluster"))
        if check(cl is not None, f"{name}: route cluster {rt.get('cluster')} defined"):
            check(cl.get("lb_policy") in ("RING_HASH", "MAGLEV"), f"{name}: lb_policy ring hash or maglev (got {cl.get('lb_policy')})")
            check(cl.get("type") == "STRICT_DNS", f"{name}: STRICT_DNS cluster")
            h2 = cl.get("typed_extension_protocol_options", {}).get("envoy.extensions.upstreams.http.v3.HttpProtocolOptions", {})
            check("http2_protocol_options" in h2.get("explicit_http_config", {}), f"{name}: HTTP/2 upstream")
            eps = [e["endpoint"]["address"]["socket_address"] for lb in cl["load_assignment"]["endpoints"] for e in lb["lb_endpoints"]]
            if headless_svc is not None:
                check(all(e["address"] == headless_svc["metadata"]["name"] for e in eps),
                      f"{name}: upstream is the headless Service {headless_svc['metadata']['name']}")
            check(all(e["port_value"] == POLICY_PORT for e in eps), f"{name}: upstream port {POLICY_PORT}")
            hc = cl.get("health_checks", [{}])[0].get("grpc_health_check", {})
            check(hc.get("service_name") == HEALTH_SERVICE, f"{name}: upstream gRPC health check of {HEALTH_SERVICE}")
    ports = {p["name"]: p["containerPort"] for p in router_container["ports"]}
    check(ing["address"]["socket_address"]["port_value"] == ports.get("grpc"), f"{name}: ingress port = router container port")
    rd = listeners.get("readiness")
    if check(rd is not None, f"{name}: readiness listener"):
        check(rd["address"]["socket_address"]["port_value"] == ports.get("ready"), f"{name}: readiness port = container port")
        check(router_container["readinessProbe"]["httpGet"]["path"] == "/ready", f"{name}: readiness probe path")
    check(cfg["admin"]["address"]["socket_address"]["address"] == "127.0.0.1", f"{name}: Envoy admin on loopback only")
    check_envoy_schema(name, cfg)


def check_envoy_schema(name, cfg):
    """Parse the whole config as Envoy's v3 Bootstrap message with the
    data-plane API's own message classes (envoy-data-plane, generated from
    envoyproxy/data-plane-api): an unknown field, a misspelt enum value or
    an unknown typed_config type fails. Field constraints that Envoy checks
    at load time (protoc-gen-validate rules) are not checked here."""
    import importlib

    types = set()

    def walk(o):
        if isinstance(o, dict):
            if "@type" in o:
                types.add(o["@type"])
            for v in o.values():
                walk(v)
        elif isinstance(o, list):
            for v in o:
                walk(v)

    walk(cfg)
    for t in sorted(types):
        full = t.removeprefix("type.googleapis.com/")
        module = "envoy_data_plane." + full.rsplit(".", 1)[0]
        try:
            importlib.import_module(module)
            PASSED[0] += 1
        except ImportError as e:
            check(False, f"{name}: @type {t} is an Envoy API type ({e})")
    from envoy_data_plane.envoy.config.bootstrap.v3 import Bootstrap
    try:
        b = Bootstrap.from_dict(cfg)
        PASSED[0] += 1
    except Exception as e:  # KeyError (unknown field), ValueError (enum), TypeError (Any)
        check(False, f"{name}: parses as envoy.config.bootstrap.v3.Bootstrap: {type(e).__name__}: {e}")
        return
    cl = {c.name: c for c in b.static_resources.clusters}.get("picket_policy")
    if check(cl is not None, f"{name}: Bootstrap has cluster picket_policy"):
        check(str(cl.lb_policy).endswith("RING_HASH") or str(cl.lb_policy).endswith("MAGLEV"),
              f"{name}: Bootstrap cluster lb_policy is ring hash or maglev ({cl.lb_policy})")
        check(str(cl.type).endswith("STRICT_DNS"), f"{name}: Bootstrap cluster type STRICT_DNS ({cl.type})")
    print(f"{name}: parsed as envoy.config.bootstrap.v3.Bootstrap (typed configs: {len(types)} types)")


def check_load_job(name, docs, repo):
    kinds = by_kind(docs)
    job = kinds.get("Job", {}).get("picket-load")
    if not check(job is not None, f"{name}: Job picket-load"):
        return
    c = job["spec"]["template"]["spec"]["containers"][0]
    argv = c["command"] + c["args"]
    check(argv[:2] == ["sim-client", "load"], f"{name}: runs sim-client load")
    check("--server" in argv and argv[argv.index("--server") + 1] == f"http://picket-router:{POLICY_PORT}", f"{name}: load goes through the router")
    main_rs = (repo / "sim-client/src/main.rs").read_text()
    for a in argv[2:]:
        if a.startswith("--"):
            field = a[2:].replace("-", "_")
            check(re.search(rf"\b{field}\s*:", main_rs) is not None, f"{name}: sim-client load knows {a}")


def toml_keys(text):
    """Dotted keys of a TOML document ("monitor.enabled" for a [monitor] table)."""
    def walk(d, prefix):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from walk(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}"
    return set(walk(tomllib.loads(text), ""))


def check_service_toml(name, text, example_keys):
    """Every key is a ServiceConfig field (the example lists them all, each
    with its default); the real binary's acceptance is run.sh's check."""
    try:
        keys = toml_keys(text)
    except tomllib.TOMLDecodeError as e:
        check(False, f"{name}: TOML parses ({e})")
        return
    check(keys <= example_keys, f"{name}: every key is a field of deploy/service.example.toml (unknown: {sorted(keys - example_keys)})")
    check({"listen", "metrics_listen", "checkpoint"} <= keys, f"{name}: sets listen, metrics_listen and checkpoint")


# ------------------------------------------------------------------ systemd


def parse_unit(text):
    sections, cur = {}, None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            cur = sections.setdefault(line[1:-1], {})
            continue
        k, _, v = line.partition("=")
        cur.setdefault(k.strip(), []).append(v.strip())
    return sections


def check_systemd(path, help_text):
    name = str(path)
    u = parse_unit(path.read_text())
    s = u.get("Service", {})

    def one(k):
        v = s.get(k, [None])
        return v[-1]

    for k, want in [
        ("DynamicUser", "yes"),
        ("ProtectSystem", "strict"),
        ("NoNewPrivileges", "yes"),
        ("ProtectHome", "yes"),
        ("PrivateTmp", "yes"),
        ("PrivateDevices", "yes"),
        ("ProtectKernelTunables", "yes"),
        ("ProtectKernelModules", "yes"),
        ("ProtectControlGroups", "yes"),
        ("RestrictSUIDSGID", "yes"),
        ("LockPersonality", "yes"),
        ("MemoryDenyWriteExecute", "yes"),
        ("Restart", "always"),
        ("KillSignal", "SIGTERM"),
        ("StateDirectory", "picket"),
        ("ConfigurationDirectory", "picket"),
        ("Type", "exec"),
    ]:
        check(one(k) == want, f"{name}: {k}={want} (got {one(k)})")
    check(one("CapabilityBoundingSet") == "", f"{name}: empty CapabilityBoundingSet")
    check(set((one("RestrictAddressFamilies") or "").split()) <= {"AF_INET", "AF_INET6", "AF_UNIX"}, f"{name}: inet and unix sockets only")
    check("@system-service" in s.get("SystemCallFilter", []), f"{name}: SystemCallFilter=@system-service")
    check(one("RestartSec") is not None, f"{name}: RestartSec")
    check("StartLimitBurst" in u.get("Unit", {}), f"{name}: StartLimitBurst bounds restart loops")
    check(u.get("Install", {}).get("WantedBy") == ["multi-user.target"], f"{name}: WantedBy multi-user.target")
    argv = one("ExecStart").split()
    check(argv[0] == "/usr/local/bin/picket-service" and argv[1] == "serve", f"{name}: ExecStart picket-service serve")
    flags, envs = serve_help_names(help_text)
    for a in argv[2:]:
        if a.startswith("--"):
            check(a in flags, f"{name}: flag {a} is one `serve --help` lists")
    check("--config" in argv and argv[argv.index("--config") + 1].startswith("/etc/picket/"),
          f"{name}: config in the ConfigurationDirectory /etc/picket")
    env = dict(e.split("=", 1) for e in s.get("Environment", []))
    for k in env:
        if k.startswith("PICKET_"):
            check(k in envs or k in ADMIN_ENVS, f"{name}: env {k} is one `serve --help` lists (or the admin issue's)")
    cred = [c.split(":", 1)[0] for c in s.get("LoadCredential", [])]
    check(env.get("PICKET_ADMIN_TOKEN_FILE", "").startswith("%d/") and env["PICKET_ADMIN_TOKEN_FILE"][3:] in cred,
          f"{name}: admin token passed as a systemd credential")
    check(env.get("PICKET_ADMIN_LISTEN", "").startswith("127.0.0.1:"), f"{name}: admin API on loopback")
    # drain_timeout_s must fit inside TimeoutStopSec.
    stop = one("TimeoutStopSec") or "90s"
    check(int(stop.rstrip("s")) > 10, f"{name}: TimeoutStopSec longer than drain_timeout_s")


# --------------------------------------------------------------- Dockerfile


def dockerfile_instructions(path):
    """(instruction, arguments) pairs from BuildKit's own Dockerfile parser
    (the `dockerfile` package wraps moby/buildkit's Go parser): a syntax
    error fails here as it would in `docker build`."""
    out = []
    for c in dockerfile.parse_file(str(path)):
        op = c.cmd.upper()
        if op == "ENV":
            args = " ".join(f"{k}={v}" for k, v in zip(c.value[::2], c.value[1::2]))
        elif c.json:
            args = " ".join(c.flags + ((json.dumps(list(c.value)),) if op in ("CMD", "ENTRYPOINT") else c.value))
        else:
            args = " ".join(c.flags + c.value)
        out.append((op, args))
    return out


def dockerignore_keeps(patterns, path):
    """Docker's rules: a pattern matches a path or any directory above it
    (`*` does not cross `/`, `**` does); the last matching pattern wins; a
    leading `!` re-includes."""
    def matches(pat, p):
        rx = re.escape(pat).replace(r"\*\*/", "(.*/)?").replace(r"\*\*", ".*").replace(r"\*", "[^/]*").replace(r"\?", "[^/]")
        parts = p.split("/")
        return any(re.fullmatch(rx, "/".join(parts[:i])) for i in range(1, len(parts) + 1))

    keep = True
    for raw in patterns:
        neg = raw.startswith("!")
        pat = (raw[1:] if neg else raw).strip("/")
        if matches(pat, path):
            keep = neg
    return keep


def check_dockerfile(repo, metadata):
    df = repo / "deploy/Dockerfile"
    text = df.read_text()
    check(text.startswith("# syntax=docker/dockerfile:1"), "Dockerfile: BuildKit syntax line (cache mounts, dockerignore beside it)")
    ins = dockerfile_instructions(df)
    ignore = [l.strip() for l in (repo / "deploy/Dockerfile.dockerignore").read_text().splitlines()
              if l.strip() and not l.strip().startswith("#")]
    stages, current = [], None
    user = None
    bins = {t["name"] for p in metadata["packages"] for t in p["targets"] if "bin" in t["kind"]}
    members = {Path(p["manifest_path"]).parent.relative_to(repo).parts[0]
               for p in metadata["packages"] if p["id"] in metadata["workspace_members"]}
    copied_top = set()
    built = set()
    for i, (op, args) in enumerate(ins):
        if op == "FROM":
            m = re.match(r"(\S+)(?:\s+AS\s+(\S+))?", args, re.I)
            check(":" in m.group(1), f"Dockerfile: base image {m.group(1)} pinned to a tag")
            current = m.group(2)
            stages.append(current)
            user = None
        elif op == "COPY":
            parts = args.split()
            frm = [p for p in parts if p.startswith("--from=")]
            srcs = [p for p in parts if not p.startswith("--")][:-1]
            if frm:
                check(frm[0][7:] in stages[:-1], f"Dockerfile: COPY {args}: stage {frm[0][7:]} defined before")
                continue
            for s in srcs:
                p = repo / s
                check(p.exists(), f"Dockerfile: COPY source {s} exists in the repository")
                check(dockerignore_keeps(ignore, s.rstrip("/")) or any(
                    dockerignore_keeps(ignore, str(f.relative_to(repo))) for f in p.rglob("*") if f.is_file()),
                    f"Dockerfile: COPY source {s} is not excluded by Dockerfile.dockerignore")
                if p.is_dir():
                    files = [f for f in p.rglob("*") if f.is_file() and "__pycache__" not in f.parts]
                    kept = [f for f in files if dockerignore_keeps(ignore, str(f.relative_to(repo)))]
                    check(len(kept) == len(files), f"Dockerfile: every file of {s} survives the dockerignore ({len(kept)}/{len(files)})")
                if current == "build":
                    copied_top.add(Path(s).parts[0])
        elif op == "RUN" and "cargo build" in args:
            check("--release" in args and "--locked" in args, "Dockerfile: cargo build --release --locked")
            built = set(re.findall(r"--bin\s+(\S+)", args))
            check(built == {"picket-service", "trainer", "sim-client"}, f"Dockerfile: builds the three binaries (got {sorted(built)})")
            for b in built:
                check(b in bins, f"Dockerfile: --bin {b} is a binary of the workspace")
                check(f"target/release/{b}" in args, f"Dockerfile: copies target/release/{b} out of the cache mount")
        elif op == "USER":
            user = args
        elif op == "HEALTHCHECK":
            check("grpc_health_probe" in args and f"-service={HEALTH_SERVICE}" in args and f":{POLICY_PORT}" in args,
                  "Dockerfile: HEALTHCHECK asks grpc.health.v1 for the policy service on its port")
        elif op == "CMD":
            argv = json.loads(args)
            check(argv[:2] == ["picket-service", "serve"], "Dockerfile: CMD picket-service serve")
    check(stages[-1] == "runtime", "Dockerfile: the last stage is the runtime")
    check(user is not None and user.split(":")[0] not in ("0", "root"), f"Dockerfile: runtime USER non-root ({user})")
    check(members <= copied_top | {"."}, f"Dockerfile: every workspace member is copied into the build stage (members {sorted(members)}, copied {sorted(copied_top)})")
    check(any(op == "COPY" and "checkpoints/default" in a for op, a in ins), "Dockerfile: bundles checkpoints/default")
    cfg_copy = next((a for op, a in ins if op == "COPY" and "service.toml" in a), "")
    check("deploy/k8s/base/service.toml" in cfg_copy, "Dockerfile: the image's config is the ConfigMap's file")
    env = " ".join(a for op, a in ins if op == "ENV")
    check("PICKET_CONFIG=/etc/picket/service.toml" in env, "Dockerfile: PICKET_CONFIG points at the bundled config")
    base_toml = (repo / "deploy/k8s/base/service.toml").read_text()
    check(re.search(r'(?m)^checkpoint = "/opt/picket/checkpoints/default"', base_toml) is not None
          and any(op == "COPY" and a.endswith("/opt/picket/checkpoints/default") for op, a in ins),
          "Dockerfile: the config's checkpoint is where the image puts it")
    check(re.search(rf'(?m)^listen = "0\.0\.0\.0:{POLICY_PORT}"', base_toml) is not None, "container config listens on all interfaces")


# ---------------------------------------------------------------- Foxglove


def proto_messages(paths):
    msgs = {}
    for p in paths:
        text = Path(p).read_text()
        pkg = re.search(r"(?m)^package\s+([\w.]+);", text).group(1)
        # Top-level messages only (nested ones are not used by the layout).
        for m in re.finditer(r"(?ms)^message\s+(\w+)\s*\{(.*?)^\}", text):
            fields = {}
            for f in re.finditer(r"(?m)^\s*(?:repeated\s+)?([\w.]+)\s+(\w+)\s*=\s*\d+;", m.group(2)):
                fields[f.group(2)] = f.group(1)
            msgs[f"{pkg}.{m.group(1)}"] = (pkg, fields)
    return msgs


def resolve_path(msgs, schema, path):
    """True if the dotted field path exists from message `schema`."""
    cur = schema
    for part in path.split("."):
        part = re.sub(r"\[.*\]$", "", part)
        if cur not in msgs:
            return False
        pkg, fields = msgs[cur]
        if part not in fields:
            return False
        t = fields[part]
        cur = t if "." in t else f"{pkg}.{t}"
    return True


def check_foxglove(repo):
    path = repo / "deploy/foxglove/picket-episode.layout.json"
    layout = json.loads(path.read_text())
    name = str(path.relative_to(repo))
    record_rs = (repo / "wire/src/log.rs").read_text()
    consts = dict(re.findall(r'pub const (TOPIC_\w+): &str = "([^"]+)";', record_rs))
    channels = {consts[t]: s for t, s in re.findall(r'\((TOPIC_\w+),\s*"([\w.]+)"\)', record_rs)}
    check(len(channels) == 7, f"{name}: read the recorder's 7 channels from wire/src/log.rs (got {len(channels)})")
    msgs = proto_messages([
        repo / "proto/picket/policy/v1/policy.proto",
        repo / "proto/picket/sim/v1/record.proto",
    ])

    def leaves(node):
        if isinstance(node, str):
            return [node]
        return leaves(node["first"]) + leaves(node["second"])

    panels = leaves(layout["layout"])
    check(set(panels) == set(layout["configById"]), f"{name}: every panel in the layout tree is configured and vice versa")
    types = {p.split("!")[0] for p in panels}
    check({"3D", "Plot", "StateTransitions"} <= types, f"{name}: 3D, Plot and StateTransitions panels (got {sorted(types)})")
    for pid, cfg in layout["configById"].items():
        kind = pid.split("!")[0]
        if kind == "3D":
            topics = cfg.get("topics", {})
            check("/scene" in topics and topics["/scene"].get("visible") is True, f"{name}: 3D panel shows /scene")
            check(channels.get("/scene") == "foxglove.SceneUpdate", f"{name}: /scene is foxglove.SceneUpdate in wire/src/log.rs")
            check(cfg.get("followTf") == "world", f"{name}: 3D panel in the recorder's frame 'world'")
        paths = [p["value"] for p in cfg.get("paths", [])]
        if "topicPath" in cfg:
            paths.append(cfg["topicPath"])
        for value in paths:
            topic, _, field = value.partition(".")
            check(topic in channels, f"{name}: {pid}: topic {topic} is recorded")
            if field and topic in channels:
                check(resolve_path(msgs, channels[topic], field), f"{name}: {pid}: {channels[topic]} has field path {field}")
    plots = [v["value"] for pid, c in layout["configById"].items() if pid.startswith("Plot!") for v in c["paths"]]
    check(any(v.endswith("hvu_damage") or v.endswith("hvu.damage") for v in plots), f"{name}: a plot of HVU damage")
    modes = [v["value"] for pid, c in layout["configById"].items() if pid.startswith("StateTransitions!") for v in c["paths"]]
    check("/picket/action.mode" in modes, f"{name}: the modes as state transitions")
    check(any(v.startswith("/picket/action.attention") for v in plots), f"{name}: a plot of the policy's attention")


# -------------------------------------------------------------------- main


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repo", required=True, type=Path)
    ap.add_argument("--rendered", required=True, type=Path, help="directory of base.yaml dev.yaml prod.yaml load-test.yaml")
    ap.add_argument("--serve-help", required=True, type=Path, help="`picket-service serve --help` output")
    ap.add_argument("--cargo-metadata", required=True, type=Path)
    ap.add_argument("--k8s-versions", default="1.30.0,1.37.0")
    a = ap.parse_args()
    repo = a.repo.resolve()
    versions = a.k8s_versions.split(",")
    help_text = a.serve_help.read_text()
    check("--config" in help_text and "PICKET_LISTEN" in help_text, "serve --help output looks like picket-service serve")
    example_keys = toml_keys((repo / "deploy/service.example.toml").read_text())

    rendered = {}
    for n in ("base", "dev", "prod", "load-test"):
        rendered[n] = load_docs(a.rendered / f"{n}.yaml")
        check(len(rendered[n]) > 0, f"{n}: rendered objects")
        validate_schemas(n, rendered[n], versions)
    strict_mode_is_on(rendered["base"], versions)

    for n in ("base", "dev", "prod"):
        docs = rendered[n]
        check_pod_hardening(n, docs)
        check_policy_objects(n, docs, help_text, with_secret=(n != "base"))
        if n != "base":
            check_references(n, docs)
            ns = {d["metadata"].get("namespace") for d in docs if d["kind"] != "Namespace"}
            nsobj = [d["metadata"]["name"] for d in docs if d["kind"] == "Namespace"]
            check(len(ns) == 1 and None not in ns and list(ns) == nsobj, f"{n}: one namespace for all, and it is created ({ns}, {nsobj})")
            for cm in by_kind(docs).get("ConfigMap", {}).values():
                if "service.toml" in cm.get("data", {}):
                    check_service_toml(f"{n}: ConfigMap service.toml", cm["data"]["service.toml"], example_keys)
    check_pod_hardening("load-test", rendered["load-test"])
    check_load_job("load-test", rendered["load-test"], repo)
    dev_hpa = by_kind(rendered["dev"])["HorizontalPodAutoscaler"]["picket-policy"]["spec"]
    prod_hpa = by_kind(rendered["prod"])["HorizontalPodAutoscaler"]["picket-policy"]["spec"]
    check(dev_hpa["maxReplicas"] < prod_hpa["minReplicas"] + prod_hpa["maxReplicas"], "overlays differ in scale")
    check(by_kind(rendered["prod"])["Deployment"]["picket-policy"]["spec"]["replicas"] >= 3, "prod: at least 3 policy pods")

    check_service_toml("deploy/k8s/base/service.toml", (repo / "deploy/k8s/base/service.toml").read_text(), example_keys)
    check_service_toml("deploy/systemd/service.toml", (repo / "deploy/systemd/service.toml").read_text(), example_keys)
    check_systemd(repo / "deploy/systemd/picket-service.service", help_text)
    check_dockerfile(repo, json.loads(a.cargo_metadata.read_text()))
    check_foxglove(repo)

    print(f"{PASSED[0]} passed, {len(FAILURES)} failed")
    return 1 if FAILURES else 0


if __name__ == "__main__":
    sys.exit(main())
