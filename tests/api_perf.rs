//! Gross performance regressions of the HTTP API (issue #7): a page of a
//! 10,000-run history, and the status under 50 concurrent clients while a
//! recoat records. The bounds are 25–50 times the targets
//! (docs/PERFORMANCE.md has the measurements) so that a busy test machine
//! passes; they catch a listing that reads every run or a status that
//! waits on the device task's pass loop, not the targets themselves.

#[path = "common/api_load.rs"]
mod api_load;
#[path = "common/collision_latency.rs"]
mod collision_latency;

use std::time::{Duration, Instant};

use api_load::{InProcessDaemon, LoadSpec, fill_runs, hammer};
use collision_latency::quantile;
use recoater::runs::{RunQuery, RunState, RunStore};
use serde_json::{Value, json};

/// Target 20 ms (issue #7).
const LIST_BOUND: Duration = Duration::from_millis(500);
/// Target 5 ms at p99 (issue #7).
const STATUS_P99_BOUND: Duration = Duration::from_millis(250);

/// The median of `n` calls of `f`, s.
fn median_of(n: usize, mut f: impl FnMut()) -> f64 {
    let v: Vec<f64> = (0..n)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    quantile(&v, 0.5)
}

/// A data directory in memory where there is one: the store syncs every
/// run it writes, and 10,000 syncs to disk take longer than the listing
/// this test is about.
fn data_dir() -> tempfile::TempDir {
    tempfile::tempdir_in("/dev/shm")
        .or_else(|_| tempfile::tempdir())
        .unwrap()
}

#[test]
fn issue_7_a_page_of_10k_runs_is_listed_quickly() {
    let dir = data_dir();
    {
        let store = RunStore::open(dir.path()).unwrap();
        fill_runs(&store, 10_000);
        let q = RunQuery {
            kind: Some("recoat".into()),
            state: Some(RunState::Collision),
            limit: 100,
            ..RunQuery::default()
        };
        assert_eq!(store.list(&q).unwrap().len(), 100);
        let t = median_of(5, || drop(store.list(&q).unwrap()));
        assert!(t < LIST_BOUND.as_secs_f64(), "store: {t:.3} s");
    }
    let d = InProcessDaemon::start(dir.path(), 1.0);
    let http = reqwest::blocking::Client::new();
    for qs in [
        "limit=100",
        "limit=100&cursor=5001",
        "limit=100&kind=recoat&status=collision",
        "limit=100&since=2000-01-01",
    ] {
        let url = d.url(&format!("/api/v1/runs?{qs}"));
        let page: Value = http.get(&url).send().unwrap().json().unwrap();
        assert_eq!(page["runs"].as_array().unwrap().len(), 100, "{qs}");
        let t = median_of(5, || {
            let r = http.get(&url).send().unwrap();
            assert!(r.status().is_success());
            r.bytes().unwrap();
        });
        assert!(
            t < LIST_BOUND.as_secs_f64(),
            "GET /api/v1/runs?{qs}: {t:.3} s"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn issue_7_status_answers_50_clients_while_a_recoat_records_and_nothing_is_lost() {
    let dir = tempfile::tempdir().unwrap();
    let d = InProcessDaemon::start(dir.path(), 1.0);
    let http = reqwest::Client::new();
    let get = |path: &str| {
        let (http, url) = (http.clone(), d.url(path));
        async move {
            let r = http.get(url).send().await.unwrap();
            assert!(r.status().is_success());
            r.json::<Value>().await.unwrap()
        }
    };
    // 310 mm at 50 mm/s: a 6.2 s pass.
    let r = http
        .post(d.url("/api/v1/recoats"))
        .json(&json!({ "velocity_mm_s": 50.0, "layer_um": 50.0 }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 202);
    let id = r.json::<Value>().await.unwrap()["id"].as_u64().unwrap();
    let t = Instant::now();
    while get("/api/v1/status").await["phase"] != "pass" {
        assert!(t.elapsed() < Duration::from_secs(60), "no pass");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let load = hammer(
        &d.url("/api/v1/status"),
        200,
        LoadSpec::back_to_back(50, Duration::from_millis(200), Duration::from_secs(3)),
    )
    .await;
    assert_eq!(load.errors, 0);
    assert!(
        load.latencies_s.len() > 100,
        "{} requests",
        load.latencies_s.len()
    );
    let p99 = quantile(&load.latencies_s, 0.99);
    assert!(p99 < STATUS_P99_BOUND.as_secs_f64(), "p99 {p99:.3} s");
    let run = loop {
        let run = get(&format!("/api/v1/runs/{id}")).await;
        if run["state"] != "queued" && run["state"] != "running" {
            break run;
        }
        assert!(t.elapsed() < Duration::from_secs(120), "run did not end");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(run["state"], "completed", "{run}");
    assert_eq!(run["lost_samples"], 0, "{run}");
    let rec = &run["recording"];
    assert_eq!(rec["recorder_lost_samples"], 0, "{run}");
    assert!(rec["trace_rows"].as_u64().unwrap() > 6000, "{run}");
    drop(http);
    d.stop().unwrap();
}
