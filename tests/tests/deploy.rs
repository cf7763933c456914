//! `compose.yaml` and `deploy/`: the compose files and the Kubernetes manifests pass their validators, and each
//! validator catches a broken copy (so these tests can fail).
//!
//! The validators are at fixed places and are installed by `make deploy-tools`, a prerequisite
//! of `make test`: Debian's `docker-compose` (v1, whose `config` needs no engine) and PyPI's
//! `kubernetes-validate` in the project's `.venv`. A missing tool fails the test; nothing is
//! skipped. The real run of the compose file under podman is `make test-compose`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const DOCKER_COMPOSE: &str = "/usr/bin/docker-compose";
/// The Kubernetes version the manifests are validated against (kubernetes-validate bundles
/// the schemas of 1.25 to 1.37).
const KUBERNETES_VERSION: &str = "1.33.0";

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").canonicalize().expect("repository root")
}

fn deploy() -> PathBuf {
    root().join("deploy")
}

fn tool(path: &Path) -> PathBuf {
    assert!(
        path.is_file(),
        "{} is missing: run `make deploy-tools` (a prerequisite of `make test`), which installs \
         docker-compose (apt) and kubernetes-validate (pip, into .venv)",
        path.display()
    );
    path.to_path_buf()
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("read {}: {e}", path.display()))
}

/// `docker-compose -f A [-f B] ARGS…`, run in the repository root.
fn docker_compose(files: &[PathBuf], args: &[&str]) -> Output {
    let mut cmd = Command::new(tool(Path::new(DOCKER_COMPOSE)));
    for f in files {
        cmd.arg("-f").arg(f);
    }
    cmd.args(args).current_dir(root()).env_remove("PMP_IMAGE");
    cmd.output().unwrap_or_else(|e| panic!("run {DOCKER_COMPOSE}: {e}"))
}

fn services(files: &[PathBuf]) -> BTreeSet<String> {
    let out = docker_compose(files, &["config", "--services"]);
    assert!(out.status.success(), "docker-compose config --services failed:\n{}", text(&out));
    String::from_utf8_lossy(&out.stdout).lines().map(str::to_owned).collect()
}

fn set(names: &[&str]) -> BTreeSet<String> {
    names.iter().map(|s| s.to_string()).collect()
}

#[test]
fn compose_file_is_valid() {
    let base = root().join("compose.yaml");
    let out = docker_compose(std::slice::from_ref(&base), &["config", "--quiet"]);
    assert!(
        out.status.success(),
        "docker-compose config rejects {}:\n{}",
        base.display(),
        text(&out)
    );
    assert_eq!(
        services(std::slice::from_ref(&base)),
        set(&["actor", "grafana", "learner", "prometheus", "replay"])
    );
    // Prometheus and Grafana are the optional `monitoring` profile; the system runs without.
    let out = docker_compose(std::slice::from_ref(&base), &["config", "--profiles"]);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "monitoring");
    let out = docker_compose(&[base], &["config"]);
    let merged = String::from_utf8_lossy(&out.stdout).into_owned();
    for name in ["prometheus", "grafana"] {
        let b = service_block(&merged, name);
        assert!(b.contains("profiles:") && b.contains("- monitoring"), "{name}:\n{b}");
    }
    for name in ["replay", "learner", "actor"] {
        assert!(!service_block(&merged, name).contains("profiles:"), "{name} needs no profile");
    }
}

/// The lines of service `name` in a `docker-compose config` output (two-space indentation).
fn service_block(merged: &str, name: &str) -> String {
    let header = format!("  {name}:");
    merged
        .lines()
        .skip_while(|l| *l != header)
        .skip(1)
        .take_while(|l| l.starts_with("    ") || l.is_empty())
        .collect::<Vec<_>>()
        .join("\n")
}

/// The monitoring profile's files: Prometheus scrapes each service on the metrics port the
/// compose file gives it, Grafana's provisioned data source is the one the dashboard uses,
/// and every file the compose file mounts exists.
#[test]
fn monitoring_profile_scrapes_every_service_and_provisions_its_dashboard() {
    let compose = read(&root().join("compose.yaml"));
    let mon = deploy().join("monitoring");
    let prom = read(&mon.join("prometheus.yml"));
    for (service, port) in [("replay", 9101), ("learner", 9102)] {
        assert!(compose.contains(&format!("PMP_METRICS_LISTEN: 0.0.0.0:{port}")), "{service}");
        assert!(prom.contains(&format!("\"{service}:{port}\"")), "{service}:{port} not scraped");
    }
    assert!(compose.contains("PMP_METRICS_LISTEN: 0.0.0.0:9103"));
    assert!(prom.contains("names: [\"actor\"]") && prom.contains("port: 9103"), "{prom}");
    let datasource = read(&mon.join("grafana/provisioning/datasources/prometheus.yml"));
    assert!(
        datasource.contains("uid: pmp-prometheus") && datasource.contains("http://prometheus:9090")
    );
    let dashboard: serde_json::Value =
        serde_json::from_str(&read(&mon.join("grafana/dashboards/pmp-drl.json"))).unwrap();
    let panels = dashboard["panels"].as_array().unwrap();
    assert!(panels.len() >= 8, "{} panels", panels.len());
    for p in panels {
        assert_eq!(p["datasource"]["uid"], "pmp-prometheus", "{}", p["title"]);
        assert!(!p["targets"].as_array().unwrap().is_empty(), "{}", p["title"]);
    }
    for line in compose.lines() {
        if let Some(mount) = line.trim().strip_prefix("- ./") {
            let host = mount.split(':').next().unwrap();
            assert!(root().join(host).exists(), "compose.yaml mounts {host}, which is missing");
        }
    }
}

#[test]
fn compose_test_override_is_valid() {
    let files = [root().join("compose.yaml"), deploy().join("compose.test.yml")];
    let out = docker_compose(&files, &["config"]);
    assert!(
        out.status.success(),
        "docker-compose config rejects the test override:\n{}",
        text(&out)
    );
    let merged = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        services(&files),
        set(&["actor", "actor-2", "grafana", "learner", "prometheus", "replay"])
    );
    assert_eq!(
        merged.matches("network_mode: host").count(),
        4,
        "every service of the test runs on the host's network:\n{merged}"
    );
    // Two actors on one host need ids and metrics ports of their own.
    for needle in [
        "PMP_ACTOR_ID: test-actor-1",
        "PMP_ACTOR_ID: test-actor-2",
        "127.0.0.1:59103",
        "127.0.0.1:59104",
    ] {
        assert!(merged.contains(needle), "{needle} missing from the merged config:\n{merged}");
    }
    assert!(!merged.contains("container_name"), "a scalable service has no container_name");
}

#[test]
fn compose_validator_catches_a_broken_file() {
    let original = read(&root().join("compose.yaml"));
    let dir = tempfile::tempdir().unwrap();
    for (from, to, expect) in [
        ("condition: service_healthy", "condition: service_happy", "service_happy"),
        ("cpus: 0.25", "cpus: lots", "cpus"),
    ] {
        let broken = original.replace(from, to);
        assert_ne!(broken, original, "the broken copy must differ: {from:?} not found");
        let file = dir.path().join("compose.yaml");
        std::fs::write(&file, broken).unwrap();
        let out = docker_compose(&[file], &["config", "--quiet"]);
        assert!(!out.status.success(), "docker-compose config accepted {to:?}:\n{}", text(&out));
        assert!(text(&out).contains(expect), "the error names {expect:?}:\n{}", text(&out));
    }
}

/// The manifests under deploy/k8s (everything but kustomization.yaml).
fn manifests() -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(deploy().join("k8s"))
        .expect("deploy/k8s")
        .map(|e| e.expect("deploy/k8s entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "yaml" || x == "yml"))
        .filter(|p| p.file_name().is_some_and(|n| n != "kustomization.yaml"))
        .collect();
    files.sort();
    assert!(files.len() >= 5, "namespace, config, replay, learner, actor: {files:?}");
    files
}

/// kubernetes-validate in strict mode (unknown fields are errors) on `files`. Passing means:
/// exit status 0, no warning (an unknown kind or apiVersion is only a warning to the tool) and
/// one "passed" line for every document.
fn kubernetes_validate(files: &[PathBuf]) -> Result<(), String> {
    let exe = tool(&root().join(".venv/bin/kubernetes-validate"));
    let out = Command::new(&exe)
        .args(["--kubernetes-version", KUBERNETES_VERSION, "--strict"])
        .args(files)
        .output()
        .unwrap_or_else(|e| panic!("run {}: {e}", exe.display()));
    let report = text(&out);
    let documents: usize =
        files.iter().map(|f| read(f).lines().filter(|l| l.starts_with("kind:")).count()).sum();
    let passed = report.matches("passed for resource").count();
    if !out.status.success() {
        return Err(format!("kubernetes-validate exited with {}:\n{report}", out.status));
    }
    if report.contains("WARN") || report.contains("ERROR") {
        return Err(format!("kubernetes-validate warned:\n{report}"));
    }
    if passed != documents {
        return Err(format!("{passed} of {documents} documents passed:\n{report}"));
    }
    Ok(())
}

#[test]
fn k8s_manifests_are_valid() {
    if let Err(e) = kubernetes_validate(&manifests()) {
        panic!("deploy/k8s against Kubernetes {KUBERNETES_VERSION}: {e}");
    }
}

#[test]
fn k8s_validator_catches_broken_manifests() {
    let actor = read(&deploy().join("k8s/actor.yaml"));
    let dir = tempfile::tempdir().unwrap();
    for (from, to, expect) in [
        // a wrong type
        ("  replicas: 2\n", "  replicas: two\n", "replicas"),
        // an unknown field (strict mode)
        ("  replicas: 2\n", "  replicaz: 2\n", "replicaz"),
        // a misspelled kind, which the tool itself only warns about
        ("kind: Deployment\n", "kind: Deploymnet\n", "Deploymnet"),
        // a probe port of the wrong type
        ("              port: metrics\n", "              port: [9103]\n", "port"),
    ] {
        let broken = actor.replacen(from, to, 1);
        assert_ne!(broken, actor, "the broken copy must differ: {from:?} not found");
        let file = dir.path().join("actor.yaml");
        std::fs::write(&file, broken).unwrap();
        match kubernetes_validate(&[file]) {
            Ok(()) => panic!("kubernetes-validate accepted {to:?}"),
            Err(e) => assert!(e.contains(expect), "the report names {expect:?}: {e}"),
        }
    }
}

#[test]
fn kustomization_lists_every_manifest() {
    let kustomization = read(&deploy().join("k8s/kustomization.yaml"));
    let mut listed = BTreeSet::new();
    let mut in_resources = false;
    for line in kustomization.lines() {
        if !line.starts_with(' ') && !line.starts_with('-') {
            in_resources = line.trim_end() == "resources:";
            continue;
        }
        if in_resources && let Some(item) = line.trim().strip_prefix("- ") {
            listed.insert(item.trim().to_owned());
        }
    }
    let present: BTreeSet<String> =
        manifests().iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
    assert_eq!(listed, present, "kustomization.yaml's resources are the manifests of deploy/k8s");
}

#[test]
fn dockerfile_builds_against_the_makefiles_torch() {
    let makefile = read(&root().join("Makefile"));
    let dockerfile = read(&deploy().join("Dockerfile"));
    let make_version = makefile
        .lines()
        .find_map(|l| l.strip_prefix("TORCH_VERSION := "))
        .expect("TORCH_VERSION in the Makefile")
        .trim();
    let docker_version = dockerfile
        .lines()
        .find_map(|l| l.strip_prefix("ARG TORCH_VERSION="))
        .expect("ARG TORCH_VERSION in deploy/Dockerfile")
        .trim();
    assert_eq!(docker_version, make_version, "deploy/Dockerfile's torch is the Makefile's");
    // The build context is the repository root: the ignore file keeps the 5 GB venv and the
    // build outputs out of it.
    let ignore = read(&root().join(".dockerignore"));
    for entry in [".venv", "target"] {
        assert!(ignore.lines().any(|l| l.trim() == entry), ".dockerignore excludes {entry}");
    }
}

/// Every Kubernetes server reads its token table from the `pmp-auth` Secret and every client
/// its token file (admin for the learner, actor for the actors) from the same mount, and the
/// files `pmp auth init` writes are the Secret's keys, with tokens that the table accepts.
#[test]
fn k8s_servers_and_clients_use_the_tokens_of_the_pmp_auth_secret() {
    let dir = tempfile::tempdir().unwrap();
    let out = crate::cli::pmp().args(["auth", "init", "--out"]).arg(dir.path()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mut keys: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    keys.sort();
    assert_eq!(keys, ["actor.token", "admin.token", "reader.token", "tokens"]);
    let table = read(&dir.path().join("tokens"));
    for role in ["admin", "actor", "reader"] {
        let line = read(&dir.path().join(format!("{role}.token")));
        assert!(line.starts_with(&format!("{role} ")) && table.contains(line.trim()), "{role}");
    }
    // A second run keeps the table.
    let again = crate::cli::pmp().args(["auth", "init", "--out"]).arg(dir.path()).output().unwrap();
    assert!(String::from_utf8_lossy(&again.stdout).contains("token table kept"));
    assert_eq!(read(&dir.path().join("tokens")), table);

    let mount = "mountPath: /var/run/pmp/auth";
    for (file, tokens, token_file) in [
        ("replay.yaml", true, None),
        ("learner.yaml", true, Some("admin.token")),
        ("actor.yaml", false, Some("actor.token")),
    ] {
        let m = read(&deploy().join("k8s").join(file));
        assert!(m.contains("secretName: pmp-auth") && m.contains(mount), "{file}");
        assert_eq!(
            m.contains("value: /var/run/pmp/auth/tokens"),
            tokens,
            "{file}: PMP_AUTH_TOKENS"
        );
        if let Some(t) = token_file {
            assert!(m.contains(&format!("value: /var/run/pmp/auth/{t}")), "{file}: {t}");
            assert!(keys.iter().any(|k| k == t));
        }
    }
}

/// TLS everywhere in Kubernetes: the servers show the certificate of the `pmp-tls` Secret, the
/// clients (the shared addresses, the probes) use `https://` and its CA, the actors mount the
/// CA alone, and the files `pmp certs` writes are the Secret's keys.
#[test]
fn k8s_servers_and_clients_speak_tls_with_the_pmp_tls_secret() {
    let dir = tempfile::tempdir().unwrap();
    let out = crate::cli::pmp().args(["certs", "--out"]).arg(dir.path()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let keys: BTreeSet<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        keys,
        set(&["ca.key", "ca.pem", "client.key", "client.pem", "server.key", "server.pem"])
    );
    let config = read(&deploy().join("k8s/configmap.yaml"));
    for line in [
        "PMP_REPLAY_ADDR: https://replay:50051",
        "PMP_LEARNER_ADDR: https://learner:50052",
        "PMP_TLS_CA: /var/run/pmp/tls/ca.pem",
    ] {
        assert!(config.contains(line), "configmap.yaml: {line}");
    }
    assert!(!config.contains("http://"), "configmap.yaml: a plain-text address");
    for (file, port) in
        [("replay.yaml", Some(50051)), ("learner.yaml", Some(50052)), ("actor.yaml", None)]
    {
        let m = read(&deploy().join("k8s").join(file));
        assert!(m.contains("secretName: pmp-tls") && m.contains("mountPath: /var/run/pmp/tls"));
        assert!(m.contains("- key: ca.pem"), "{file}: the CA");
        assert_eq!(m.contains("- key: server.key"), port.is_some(), "{file}: the server key");
        assert!(!m.contains("ca.key"), "{file}: the CA's key stays out of the cluster");
        if let Some(port) = port {
            for v in ["/var/run/pmp/tls/server.pem", "/var/run/pmp/tls/server.key"] {
                assert!(m.contains(&format!("value: {v}")), "{file}: {v}");
            }
            // Kubernetes' gRPC probe speaks plain text only.
            assert!(!m.contains("grpc:"), "{file}: a plain-text gRPC probe");
            let probe = format!("command: [\"pmp\", \"health\", \"https://127.0.0.1:{port}\"]");
            assert_eq!(m.matches(&probe).count(), 3, "{file}: startup, readiness, liveness");
        }
        for key in ["ca.pem", "server.pem", "server.key"] {
            assert!(keys.contains(key));
        }
    }
}

/// compose.yaml runs TLS only: the replay and the learner make the development set on the
/// `tls` volume and show it, every client address is `https://` and checks the volume's CA,
/// and the healthchecks speak TLS.
#[test]
fn compose_servers_and_clients_speak_tls() {
    let out = docker_compose(&[root().join("compose.yaml")], &["config"]);
    assert!(out.status.success(), "{}", text(&out));
    let merged = String::from_utf8_lossy(&out.stdout).into_owned();
    for name in ["replay", "learner"] {
        let b = service_block(&merged, name);
        for needle in [
            "PMP_TLS_CERT: /var/lib/pmp/tls/server.pem",
            "PMP_TLS_KEY: /var/lib/pmp/tls/server.key",
            "PMP_TLS_INIT: \"true\"",
            "PMP_TLS_CA: /var/lib/pmp/tls/ca.pem",
            "pmp health https://127.0.0.1:",
            "tls:/var/lib/pmp/tls:rw",
        ] {
            assert!(b.contains(needle), "{name}: {needle} missing:\n{b}");
        }
    }
    let actor = service_block(&merged, "actor");
    for needle in [
        "PMP_REPLAY_ADDR: https://replay:50051",
        "PMP_LEARNER_ADDR: https://learner:50052",
        "PMP_TLS_CA: /var/lib/pmp/tls/ca.pem",
        "tls:/var/lib/pmp/tls:ro",
    ] {
        assert!(actor.contains(needle), "actor: {needle} missing:\n{actor}");
    }
    assert!(service_block(&merged, "learner").contains("PMP_REPLAY_ADDR: https://replay:50051"));
}
