//! The `recoater positioner` commands as subprocesses, on their file
//! contract: fit, plan, and bad files rejected with exit code 2.

use std::path::Path;
use std::process::Command;

fn recoater(dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_recoater"))
        .current_dir(dir)
        .args(args)
        .output()
        .unwrap()
}

fn ok(o: &std::process::Output) {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn fit_then_plan_follows_the_file_contract() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path();
    ok(&recoater(
        p,
        &[
            "positioner",
            "simulate",
            "--out",
            "sweep.csv",
            "--seed",
            "3",
        ],
    ));
    // Split the sweep in two files in time order: the fit must treat them
    // as one history.
    let text = std::fs::read_to_string(p.join("sweep.csv")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let half = lines.len() / 2;
    std::fs::write(p.join("a.csv"), lines[..half].join("\n")).unwrap();
    let second = std::iter::once(lines[0])
        .chain(lines[half..].iter().copied())
        .collect::<Vec<_>>();
    std::fs::write(p.join("b.csv"), second.join("\n")).unwrap();
    ok(&recoater(
        p,
        &["positioner", "fit", "a.csv", "b.csv", "--out", "model.json"],
    ));
    let model: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p.join("model.json")).unwrap()).unwrap();
    assert!(model["id"].as_str().unwrap().starts_with("pz-"));
    assert!(model["fit_left"]["rms_um"].as_f64().unwrap() < 0.3);

    std::fs::write(p.join("targets.csv"), "target_um\n10\n40\n25\n").unwrap();
    ok(&recoater(
        p,
        &[
            "positioner",
            "plan",
            "--model",
            "model.json",
            "--targets",
            "targets.csv",
            "--out",
            "plan.csv",
        ],
    ));
    let plan = std::fs::read_to_string(p.join("plan.csv")).unwrap();
    let mut rows = plan.lines();
    assert_eq!(rows.next(), Some("target_index,left_v,right_v"));
    let rows: Vec<Vec<f64>> = rows
        .map(|l| l.split(',').map(|c| c.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 3);
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r[0], i as f64);
        assert!((0.0..=10.0).contains(&r[1]) && (0.0..=10.0).contains(&r[2]));
        // The right stack is stronger: it needs less voltage for a level blade.
        assert!(r[2] < r[1], "{r:?}");
    }
    // Hysteresis: coming down from 40 µm, the blade is higher for a given
    // voltage than on the way up, so 25 µm needs less voltage than when
    // approached from 0 V (the sweep ends at 0 V).
    std::fs::write(p.join("up.csv"), "target_um\n25\n").unwrap();
    ok(&recoater(
        p,
        &[
            "positioner",
            "plan",
            "--model",
            "model.json",
            "--targets",
            "up.csv",
            "--out",
            "up_plan.csv",
        ],
    ));
    let up: Vec<f64> = std::fs::read_to_string(p.join("up_plan.csv"))
        .unwrap()
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .map(|c| c.parse().unwrap())
        .collect();
    assert!(
        rows[2][1] < up[1] - 0.1,
        "falling {} vs rising {}",
        rows[2][1],
        up[1]
    );

    std::fs::write(p.join("sides.csv"), "left_um,right_um\n20,21\n").unwrap();
    ok(&recoater(
        p,
        &[
            "positioner",
            "plan",
            "--model",
            "model.json",
            "--targets",
            "sides.csv",
            "--out",
            "plan2.csv",
        ],
    ));
    assert_eq!(
        std::fs::read_to_string(p.join("plan2.csv"))
            .unwrap()
            .lines()
            .count(),
        2
    );
}

#[test]
fn bad_files_exit_2_naming_file_line_and_column() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path();
    let cases = [
        ("t_s,left_um,right_um\n0,0,0\n", "bad.csv:1: column `daq_v`"),
        (
            "t_s,daq_v,left_um,right_um\n0,0,0,0\n1,abc,0,0\n",
            "bad.csv:3: column `daq_v`",
        ),
        (
            "t_s,daq_v,left_um,right_um\n1,0,0,0\n0.5,1,0,0\n",
            "bad.csv:3: column `t_s`",
        ),
        (
            "t_s,daq_v,left_um,right_um\n0,12,0,0\n",
            "bad.csv:2: column `daq_v`",
        ),
        (
            "t_s,left_v,right_v,left_um,right_um\n0,1,-1,0,0\n",
            "bad.csv:2: column `right_v`",
        ),
    ];
    for (text, want) in cases {
        std::fs::write(p.join("bad.csv"), text).unwrap();
        let o = recoater(p, &["positioner", "fit", "bad.csv", "--out", "m.json"]);
        assert_eq!(o.status.code(), Some(2), "{text}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(want), "{err} should contain {want}");
        assert!(!p.join("m.json").exists(), "no model from a bad file");
    }
    ok(&recoater(p, &["positioner", "simulate", "--out", "s.csv"]));
    ok(&recoater(
        p,
        &["positioner", "fit", "s.csv", "--out", "m.json"],
    ));
    for (text, want) in [
        ("height\n1\n", "t.csv:1: column `target_um`"),
        ("target_um\n10\nx\n", "t.csv:3: column `target_um`"),
        (
            "target_um\n10\n500\n",
            "t.csv:3: left target 500.000 µm is outside the achievable range",
        ),
    ] {
        std::fs::write(p.join("t.csv"), text).unwrap();
        let o = recoater(
            p,
            &[
                "positioner",
                "plan",
                "--model",
                "m.json",
                "--targets",
                "t.csv",
                "--out",
                "plan.csv",
            ],
        );
        assert_eq!(o.status.code(), Some(2));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(want), "{err} should contain {want}");
        assert!(!p.join("plan.csv").exists(), "no partial plan");
    }
    std::fs::write(p.join("m2.json"), "{\"id\": 3}").unwrap();
    std::fs::write(p.join("t.csv"), "target_um\n10\n").unwrap();
    let o = recoater(
        p,
        &[
            "positioner",
            "plan",
            "--model",
            "m2.json",
            "--targets",
            "t.csv",
            "--out",
            "plan.csv",
        ],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("m2.json:1: column"));
}

#[test]
fn plot_writes_an_svg_of_the_loop_and_the_model() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path();
    ok(&recoater(p, &["positioner", "simulate", "--out", "s.csv"]));
    ok(&recoater(
        p,
        &["positioner", "fit", "s.csv", "--out", "m.json"],
    ));
    ok(&recoater(
        p,
        &[
            "positioner",
            "plot",
            "--model",
            "m.json",
            "--sweep",
            "s.csv",
            "--out",
            "loop.svg",
        ],
    ));
    let svg = std::fs::read_to_string(p.join("loop.svg")).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.contains("<polyline"),
        "an SVG with lines"
    );
    assert!(svg.contains("DAQ voltage"), "axis labels drawn");
}
