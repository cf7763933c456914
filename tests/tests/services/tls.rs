//! TLS end to end: a CA and a server certificate for 127.0.0.1 made with the `openssl`
//! command, a replay and a learner that speak TLS only, an actor that reaches both by
//! `https://` with that CA, and the clients that must be turned away.

use super::*;

/// `dir/ca.pem` and a server certificate `dir/server.pem` (key `dir/server.key`) it signed,
/// for 127.0.0.1 and localhost.
fn make_certificates(dir: &Path) {
    let run = |args: &[&str]| {
        let out = Command::new("openssl").args(args).current_dir(dir).output().expect(
            "the `openssl` command (Debian's openssl package) makes the test's certificates",
        );
        assert!(out.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    };
    let ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"];
    let mut ca = vec!["req", "-x509"];
    ca.extend(ec);
    ca.extend(["-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=pmp test CA"]);
    run(&ca);
    let mut csr = vec!["req"];
    csr.extend(ec);
    csr.extend(["-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost"]);
    run(&csr);
    std::fs::write(
        dir.join("ext.cnf"),
        "subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n\
         keyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n",
    )
    .unwrap();
    run(&[
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "server.pem",
        "-days",
        "2",
        "-extfile",
        "ext.cnf",
    ]);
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
    let t0 = Instant::now();
    loop {
        let out = pmp()
            .args(["status", "--json", "--learner"])
            .arg(&learner_url)
            .args(ca_opt)
            .output()
            .unwrap();
        let updates = serde_json::from_slice::<serde_json::Value>(&out.stdout)
            .ok()
            .and_then(|v| v["updates"].as_u64())
            .unwrap_or(0);
        if updates >= 50 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(240),
            "no updates over TLS ({}):\n{}\n{}",
            String::from_utf8_lossy(&out.stderr),
            learner.text(),
            a0.text()
        );
        std::thread::sleep(Duration::from_millis(500));
    }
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
