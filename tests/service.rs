//! The service's request handler: never panics on what a client sends, and
//! a refused request changes nothing.

use litee::service::protocol::{decode, encode, Embeddings, Reply, Request, WireConfig};
use litee::service::{Service, Settings, SnapshotEvery};
use litee::Config;
use proptest::prelude::*;

fn request(seq: u64, op: &str) -> Request {
    Request {
        v: 1,
        client: "t".into(),
        seq,
        op: op.into(),
        run: Some("r".into()),
        config: None,
        embeddings: None,
        env_ids: None,
        state: None,
    }
}

fn service_with_a_run(settings: Settings) -> Service {
    let mut service = Service::new(settings).unwrap();
    let open = Request {
        config: Some(WireConfig::from_config(&Config {
            scope: litee::Scope::Episode,
            ..Config::new(3)
        })),
        ..request(1, "open")
    };
    let reply: Reply = decode(&service.handle(&encode(&open))).unwrap();
    assert!(reply.ok, "{reply:?}");
    service
}

fn observe(seq: u64, rows: &[f64], ids: Vec<u64>) -> Vec<u8> {
    encode(&Request {
        embeddings: Some(Embeddings::from_f64(rows, 3)),
        env_ids: Some(ids),
        ..request(seq, "observe")
    })
}

fn state(service: &Service) -> Vec<u8> {
    service.runs().get("r").unwrap().export()
}

proptest! {
    #[test]
    fn arbitrary_bytes_get_an_error_reply_and_change_nothing(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
        let mut service = service_with_a_run(Settings::default());
        let before = state(&service);
        let reply: Reply = decode(&service.handle(&bytes)).unwrap();
        prop_assert!(!reply.ok);
        prop_assert_eq!(state(&service), before);
    }

    #[test]
    fn damaged_requests_never_panic_and_refusals_change_nothing(
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6),
    ) {
        let mut service = service_with_a_run(Settings::default());
        let mut bytes = observe(2, &[1.0, 2.0, 3.0, 0.5, 0.0, -1.0], vec![4, 9]);
        for (at, value) in flips {
            let i = at.index(bytes.len());
            bytes[i] = value;
        }
        let before = state(&service);
        let reply: Reply = decode(&service.handle(&bytes)).unwrap();
        if !reply.ok {
            prop_assert_eq!(state(&service), before);
        }
    }
}

#[test]
fn rows_trigger_snapshots_and_a_new_service_restores_them() {
    let dir = std::env::temp_dir().join(format!("litee-service-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let settings = Settings {
        data_dir: Some(dir.clone()),
        snapshot_every: SnapshotEvery {
            interval: None,
            rows: Some(4),
        },
        ..Settings::default()
    };
    let mut service = service_with_a_run(settings.clone());
    let rows = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    service.handle(&observe(2, &rows, vec![0, 1]));
    service.handle(&observe(3, &rows, vec![0, 1]));
    let at_four = state(&service);
    service.handle(&observe(4, &rows, vec![0, 1]));
    let restored = Service::new(settings).unwrap();
    assert_eq!(state(&restored), at_four, "the snapshot taken at 4 rows");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn episode_envs_are_limited_per_run() {
    let mut service = service_with_a_run(Settings {
        max_envs: 2,
        ..Settings::default()
    });
    let ok: Reply = decode(&service.handle(&observe(2, &[1.0; 6], vec![0, 1]))).unwrap();
    assert!(ok.ok);
    let refused: Reply = decode(&service.handle(&observe(3, &[1.0; 3], vec![7]))).unwrap();
    assert_eq!(refused.error.unwrap().code, "too_many_envs");
    let end = Request {
        env_ids: Some(vec![0]),
        ..request(4, "end_episodes")
    };
    service.handle(&encode(&end));
    let now_ok: Reply = decode(&service.handle(&observe(5, &[1.0; 3], vec![7]))).unwrap();
    assert!(now_ok.ok);
}
