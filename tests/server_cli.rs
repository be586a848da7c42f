//! The `litee-server` binary: its command line, and a real socket.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use litee::service::protocol::{decode, encode, Reply, Request};

const BINARY: &str = env!("CARGO_BIN_EXE_litee-server");

#[test]
fn version_help_and_bad_flags() {
    let version = Command::new(BINARY).arg("--version").output().unwrap();
    assert!(version.status.success());
    assert_eq!(
        String::from_utf8_lossy(&version.stdout).trim(),
        format!("litee-server {}", env!("CARGO_PKG_VERSION"))
    );
    let help = Command::new(BINARY).arg("--help").output().unwrap();
    assert!(String::from_utf8_lossy(&help.stdout).contains("--snapshot-every"));
    let bad = Command::new(BINARY)
        .arg("--max-runs=many")
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    let every = Command::new(BINARY)
        .args(["--snapshot-every", "10d"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&every.stderr).contains("unknown unit"));
}

#[test]
fn a_bad_endpoint_is_reported_and_the_exit_code_is_1() {
    let out = Command::new(BINARY)
        .args(["--bind", "carrier-pigeon://x"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot bind carrier-pigeon://x"));
}

#[test]
fn answers_a_ping_over_tcp_and_stops_on_sigterm() {
    let mut child = Command::new(BINARY)
        .args(["--bind", "tcp://127.0.0.1:*"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let endpoint = lines
        .by_ref()
        .map_while(Result::ok)
        .find_map(|line| line.split("endpoint=").nth(1).map(|e| e.trim().to_string()))
        .unwrap();
    let context = zmq::Context::new();
    let socket = context.socket(zmq::DEALER).unwrap();
    socket.set_rcvtimeo(5000).unwrap();
    socket.connect(&endpoint).unwrap();
    let ping = Request {
        v: 1,
        client: "rust".into(),
        seq: 1,
        op: "ping".into(),
        run: None,
        config: None,
        embeddings: None,
        env_ids: None,
        state: None,
        observed: None,
        episode_ends: None,
    };
    socket.send(encode(&ping).unwrap(), 0).unwrap();
    let reply: Reply = decode(&socket.recv_bytes(0).unwrap()).unwrap();
    assert!(reply.ok);
    assert_eq!(reply.seq, Some(1));
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    assert!(child.wait().unwrap().success());
}
