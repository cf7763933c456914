//! TLS end to end: a CA and a server certificate for 127.0.0.1 made with the `openssl`
//! command (and, for mutual TLS, the development set of `pmp certs` / `--tls-init`), a replay
//! and a learner that speak TLS only, an actor that reaches both by `https://` with that CA,
//! and the clients that must be turned away.

use super::*;

/// Runs the `openssl` command in `dir`.
fn openssl(dir: &Path, args: &[&str]) {
    let out =
        Command::new("openssl").args(args).current_dir(dir).output().expect(
            "the `openssl` command (Debian's openssl package) makes the test's certificates",
        );
    assert!(out.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

/// The key options of every key the tests make.
const EC_KEY: [&str; 5] = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"];

/// `dir/NAME.pem` (key `dir/NAME.key`) for `subject`, signed by `dir/ca.pem` with the X.509
/// extensions `ext` (lines of an openssl extension file).
fn signed_certificate(dir: &Path, name: &str, subject: &str, ext: &str) {
    let (key, csr, pem, cnf) = (
        format!("{name}.key"),
        format!("{name}.csr"),
        format!("{name}.pem"),
        format!("{name}.cnf"),
    );
    let mut req = vec!["req"];
    req.extend(EC_KEY);
    req.extend(["-keyout", &key, "-out", &csr, "-subj", subject]);
    openssl(dir, &req);
    std::fs::write(dir.join(&cnf), ext).unwrap();
    openssl(
        dir,
        &[
            "x509",
            "-req",
            "-in",
            &csr,
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-out",
            &pem,
            "-days",
            "2",
            "-extfile",
            &cnf,
        ],
    );
}

/// `dir/ca.pem` and a server certificate `dir/server.pem` (key `dir/server.key`) it signed,
/// for 127.0.0.1 and localhost.
fn make_certificates(dir: &Path) {
    let mut ca = vec!["req", "-x509"];
    ca.extend(EC_KEY);
    ca.extend(["-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=pmp test CA"]);
    openssl(dir, &ca);
    signed_certificate(
        dir,
        "server",
        "/CN=localhost",
        "subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n\
         keyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n",
    );
}

/// Waits until `pmp status` (with the client options `opts`) reports 50 updates of the
/// learner at `url` (within 240 s, else the logs of `learner` and `actor`).
fn wait_for_updates(url: &str, opts: &[&std::ffi::OsStr], learner: &mut Proc, actor: &mut Proc) {
    let t0 = Instant::now();
    loop {
        let out =
            pmp().args(["status", "--json", "--learner"]).arg(url).args(opts).output().unwrap();
        let updates = serde_json::from_slice::<serde_json::Value>(&out.stdout)
            .ok()
            .and_then(|v| v["updates"].as_u64())
            .unwrap_or(0);
        if updates >= 50 {
            return;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(240),
            "no updates over TLS ({}):\n{}\n{}",
            String::from_utf8_lossy(&out.stderr),
            learner.text(),
            actor.text()
        );
        std::thread::sleep(Duration::from_millis(500));
    }
}

/// `pmp health ADDR` with `extra` options: its exit status and output.
fn health(addr: &str, extra: &[&std::ffi::OsStr]) -> (bool, String) {
    let out = pmp().arg("health").arg(addr).args(extra).output().unwrap();
    let text =
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

/// A replay and a learner with `--tls-cert`/`--tls-key` train with an actor that reaches them
/// by `https://` and checks their certificate against `--tls-ca`; a plain-text client, a
/// client that does not know the CA, and a server given a certificate without its key (or a
/// key that is not a PEM key) are refused with what went wrong.
#[test]
fn replay_learner_and_actor_train_over_tls_and_plain_or_untrusted_clients_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let certs = dir.path().join("certs");
    std::fs::create_dir(&certs).unwrap();
    make_certificates(&certs);
    let (ca, cert, key) =
        (certs.join("ca.pem"), certs.join("server.pem"), certs.join("server.key"));
    let tls_args = |c: &mut Command| {
        c.arg("--tls-cert").arg(&cert).arg("--tls-key").arg(&key).arg("--tls-ca").arg(&ca);
    };
    let cache = dir.path().join("cache");

    let mut rc = replay_cmd("127.0.0.1:0", &dir.path().join("replay.snap"));
    tls_args(&mut rc);
    let mut replay = Proc::start("replay", rc);
    let raddr = replay.wait_addr(Duration::from_secs(30));
    let replay_url = format!("https://{raddr}");
    let mut lc = learner_cmd(&replay_url, &dir.path().join("learner"), &cache, 1_000_000, 60.0);
    tls_args(&mut lc);
    let mut learner = Proc::start("learner", lc);
    let laddr = learner.wait_addr(Duration::from_secs(120));
    let learner_url = format!("https://{laddr}");
    let mut ac = actor_cmd("a0", &replay_url, &learner_url, &cache);
    ac.arg("--tls-ca").arg(&ca);
    let mut a0 = Proc::start("actor-0", ac);

    // Training goes on over TLS: the learner samples what the actor inserted.
    let ca_opt = [std::ffi::OsStr::new("--tls-ca"), ca.as_os_str()];
    wait_for_updates(&learner_url, &ca_opt, &mut learner, &mut a0);
    for addr in [&replay_url, &learner_url] {
        let (ok, text) = health(addr, &ca_opt);
        assert!(ok && text.contains("SERVING"), "{addr}: {text}");
        // Plain text to a TLS port: no answer.
        let (ok, text) = health(&addr.replace("https://", "http://"), &[]);
        assert!(!ok, "plain text was answered: {text}");
        // A client that does not know the CA refuses the server's certificate.
        let (ok, text) = health(addr, &[]);
        assert!(!ok && text.contains("UnknownIssuer"), "{addr}: {text}");
    }

    // Half a TLS set-up, or a key file that holds no key, is refused before listening.
    let out = pmp().args(["replay", "--listen", "127.0.0.1:0", "--tls-cert"]).arg(&cert).output();
    let out = out.unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--tls-key"));
    let out = pmp()
        .args(["replay", "--listen", "127.0.0.1:0", "--metrics-listen", "off", "--tls-cert"])
        .arg(&cert)
        .arg("--tls-key")
        .arg(&ca)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("no PEM `PRIVATE KEY` block")
            && err.contains("ca.pem"),
        "{err}"
    );

    a0.term();
    let _ = a0.wait_exit(Duration::from_secs(30));
    learner.stop();
    replay.stop();
}

/// Mutual TLS with the development certificates of `pmp certs` / `--tls-init`: a replay and
/// a learner started with `--tls-init` on one empty directory share the set the first one
/// makes, and with `--tls-client-ca` train with an actor that shows the set's client
/// certificate (the learner shows it to the replay too); a client without a certificate, or
/// with one another set's CA signed, is turned away at the handshake; a client CA without the
/// server's own certificate is refused before listening.
#[test]
fn with_a_client_ca_only_clients_with_its_certificates_get_in() {
    let dir = tempfile::tempdir().unwrap();
    let certs = dir.path().join("certs");
    let other = dir.path().join("other");
    let out = pmp().arg("certs").arg("--out").arg(&other).output().unwrap();
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && said.contains("written"), "{said}");
    let ca = certs.join("ca.pem");
    let path = |d: &Path, f: &str| d.join(f).into_os_string();
    let identity = |d: &Path| -> Vec<std::ffi::OsString> {
        vec![
            "--tls-ca".into(),
            ca.clone().into_os_string(),
            "--tls-client-cert".into(),
            path(d, "client.pem"),
            "--tls-client-key".into(),
            path(d, "client.key"),
        ]
    };
    let server_args = |c: &mut Command| {
        c.arg("--tls-cert")
            .arg(certs.join("server.pem"))
            .arg("--tls-key")
            .arg(certs.join("server.key"))
            .arg("--tls-init")
            .arg("--tls-client-ca")
            .arg(&ca)
            .args(identity(&certs));
    };
    let cache = dir.path().join("cache");
    let mut rc = replay_cmd("127.0.0.1:0", &dir.path().join("replay.snap"));
    server_args(&mut rc);
    let mut replay = Proc::start("replay", rc);
    let replay_url = format!("https://{}", replay.wait_addr(Duration::from_secs(30)));
    let mut lc = learner_cmd(&replay_url, &dir.path().join("learner"), &cache, 1_000_000, 60.0);
    server_args(&mut lc);
    let mut learner = Proc::start("learner", lc);
    let learner_url = format!("https://{}", learner.wait_addr(Duration::from_secs(120)));
    // The replay made the set; the learner kept it.
    assert!(replay.text().contains("TLS certificates written"), "{}", replay.text());
    assert!(learner.text().contains("TLS certificates kept"), "{}", learner.text());
    let mut ac = actor_cmd("a0", &replay_url, &learner_url, &cache);
    ac.args(identity(&certs));
    let mut a0 = Proc::start("actor-0", ac);

    let with_cert: Vec<std::ffi::OsString> = identity(&certs);
    let with_cert: Vec<&std::ffi::OsStr> = with_cert.iter().map(|s| s.as_os_str()).collect();
    wait_for_updates(&learner_url, &with_cert, &mut learner, &mut a0);
    let ca_only = [std::ffi::OsStr::new("--tls-ca"), ca.as_os_str()];
    let stranger: Vec<std::ffi::OsString> = identity(&other);
    let stranger: Vec<&std::ffi::OsStr> = stranger.iter().map(|s| s.as_os_str()).collect();
    for addr in [&replay_url, &learner_url] {
        let (ok, text) = health(addr, &with_cert);
        assert!(ok && text.contains("SERVING"), "{addr}: {text}");
        let (ok, text) = health(addr, &ca_only);
        assert!(
            !ok && !text.contains("panicked"),
            "{addr} let in a client without a certificate: {text}"
        );
        let (ok, text) = health(addr, &stranger);
        assert!(!ok && !text.contains("panicked"), "{addr} let in another CA's client: {text}");
    }
    // A client CA without the server's own certificate is half a set-up.
    let out = pmp()
        .args(["replay", "--listen", "127.0.0.1:0", "--metrics-listen", "off", "--tls-client-ca"])
        .arg(&ca)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--tls-cert"), "{err}");

    a0.term();
    let _ = a0.wait_exit(Duration::from_secs(30));
    learner.stop();
    replay.stop();
}
