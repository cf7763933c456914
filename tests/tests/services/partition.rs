//! An actor on another machine, as near as one machine gets: a network namespace of its own
//! joined to the test's by a veth pair (`ip netns`, `ip link`, `iptables`; needs
//! CAP_NET_ADMIN, i.e. root), with the replay and the learner listening on the pair's address.
//! The namespace is cut off for 30 s (iptables DROP inside it: packets vanish, as on a broken
//! link, no error comes back) and then healed.

use super::*;

/// A network namespace and the veth pair to it; removed when dropped.
struct Netns {
    name: String,
    host_if: String,
    /// The test side's address on the pair.
    host_ip: String,
}

fn ip(args: &[&str]) {
    let out = Command::new("ip").args(args).output().expect("the `ip` command (iproute2)");
    assert!(
        out.status.success(),
        "ip {args:?}: {} (this test needs CAP_NET_ADMIN: root)",
        String::from_utf8_lossy(&out.stderr)
    );
}

impl Netns {
    fn create() -> Netns {
        let pid = std::process::id();
        let name = format!("pmp-part-{pid}");
        let (host_if, ns_if) = (format!("pmph{}", pid % 100_000), format!("pmpa{}", pid % 100_000));
        // A /30 of 10.213.0.0/16 picked by the pid, so two runs side by side do not clash.
        let block = pid % 16_384;
        let (b, c) = (block / 64, (block % 64) * 4);
        let host_ip = format!("10.213.{b}.{}", c + 1);
        let ns_ip = format!("10.213.{b}.{}", c + 2);
        let _ = Command::new("ip").args(["netns", "del", &name]).output();
        let _ = Command::new("ip").args(["link", "del", &host_if]).output();
        ip(&["netns", "add", &name]);
        let net = Netns { name, host_if, host_ip };
        ip(&["link", "add", &net.host_if, "type", "veth", "peer", "name", &ns_if]);
        ip(&["link", "set", &ns_if, "netns", &net.name]);
        ip(&["addr", "add", &format!("{}/30", net.host_ip), "dev", &net.host_if]);
        ip(&["link", "set", &net.host_if, "up"]);
        ip(&["-n", &net.name, "addr", "add", &format!("{ns_ip}/30"), "dev", &ns_if]);
        ip(&["-n", &net.name, "link", "set", &ns_if, "up"]);
        ip(&["-n", &net.name, "link", "set", "lo", "up"]);
        net
    }

    /// `cmd` run inside the namespace (same program, arguments and environment).
    fn inside(&self, cmd: &Command) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.name]).arg(cmd.get_program()).args(cmd.get_args());
        for (k, v) in cmd.get_envs() {
            if let Some(v) = v {
                c.env(k, v);
            }
        }
        c
    }

    /// Cuts the namespace off (every packet in or out dropped) or heals it.
    fn cut(&self, on: bool) {
        let rules: &[&[&str]] = if on {
            &[&["-A", "INPUT", "-j", "DROP"], &["-A", "OUTPUT", "-j", "DROP"]]
        } else {
            &[&["-F"]]
        };
        for r in rules {
            let out = Command::new("ip")
                .args(["netns", "exec", &self.name, "iptables"])
                .args(*r)
                .output()
                .expect("iptables");
            assert!(
                out.status.success(),
                "iptables {r:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = Command::new("ip").args(["link", "del", &self.host_if]).output();
        let _ = Command::new("ip").args(["netns", "del", &self.name]).output();
    }
}

/// One actor beside the replay and the learner, one across a veth pair in its own namespace.
/// Cut off for 30 s, the far actor sends nothing and the near one keeps training going;
/// healed, the far actor reconnects by itself and streams again; at the end
/// each actor's acknowledged transitions are exactly what the replay holds of its stream.
#[test]
fn an_actor_cut_off_for_thirty_seconds_rejoins_by_itself_and_loses_nothing_acknowledged() {
    let net = Netns::create();
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let rt = rt();
    let listen = format!("{}:0", net.host_ip);
    let mut replay = Proc::start("replay", replay_cmd(&listen, &dir.path().join("replay.snap")));
    let raddr = replay.wait_addr(Duration::from_secs(30));
    let mut learner = Proc::start(
        "learner",
        learner_cmd_on(&listen, &raddr, &dir.path().join("learner"), &cache, 1_000_000, 15.0),
    );
    let laddr = learner.wait_addr(Duration::from_secs(120));
    let mut near = Proc::start("actor-near", actor_cmd("near", &raddr, &laddr, &cache));
    let mut far = Proc::start("actor-far", net.inside(&actor_cmd("far", &raddr, &laddr, &cache)));
    let updates =
        |rt: &tokio::runtime::Runtime| learner_status(rt, &laddr).map_or(0, |s| s.updates);

    let t0 = Instant::now();
    loop {
        let st = replay_stats(&rt, &raddr);
        if stream(&st, "near") > 0 && stream(&st, "far") > 0 && updates(&rt) >= 100 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(240),
            "both actors did not stream: {st:?}\n{}\n{}",
            far.text(),
            learner.text()
        );
        std::thread::sleep(Duration::from_millis(200));
    }

    net.cut(true);
    std::thread::sleep(Duration::from_secs(2));
    let (cut_updates, cut_far) = (updates(&rt), stream(&replay_stats(&rt, &raddr), "far"));
    std::thread::sleep(Duration::from_secs(28));
    assert!(far.child.try_wait().unwrap().is_none(), "the far actor gave up:\n{}", far.text());
    let st = replay_stats(&rt, &raddr);
    assert_eq!(stream(&st, "far"), cut_far, "packets crossed the cut: {st:?}");
    let during = updates(&rt);
    assert!(
        during >= cut_updates + 100,
        "training stopped with the far actor cut off: {cut_updates} -> {during}"
    );

    net.cut(false);
    let t1 = Instant::now();
    while stream(&replay_stats(&rt, &raddr), "far") <= cut_far {
        assert!(
            t1.elapsed() < Duration::from_secs(120),
            "the far actor did not come back:\n{}",
            far.text()
        );
        std::thread::sleep(Duration::from_millis(250));
    }

    near.stop();
    far.stop();
    let st = replay_stats(&rt, &raddr);
    for (p, id) in [(&mut near, "near"), (&mut far, "far")] {
        let r = actor_report(p);
        assert_eq!(
            stream(&st, id),
            r["transitions_acked"].as_u64().unwrap(),
            "{id}: the replay holds another count than the actor was told: {r} {st:?}"
        );
    }
    let r = actor_report(&mut far);
    eprintln!(
        "far actor across the pair: {} env steps, insert reconnects {}, policy lag {}",
        r["env_steps"], r["insert_reconnects"], r["mean_policy_lag"]
    );
    learner.stop();
    replay.stop();
}
