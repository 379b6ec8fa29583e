//! `recoater force fit|apply` as subprocesses on their file contract.

use std::fmt::Write as _;
use std::path::Path;
use std::process::Command;

use sim_hal::flexure::FlexureResponse;

fn recoater(dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_recoater"))
        .current_dir(dir)
        .args(args)
        .output()
        .unwrap()
}

/// A calibration session like the thesis's: unloaded readings between
/// weights, normal 1–50 g and shear 50–150 g at three positions.
fn cal_csv(positions: &[f64]) -> String {
    let r = FlexureResponse::default();
    let mut s = String::from(
        "t_s,mass_g,axis,position,normal_left_uv,normal_right_uv,shear_left_uv,shear_right_uv\n",
    );
    let mut t = 0.0;
    for &p in positions {
        for (axis, masses) in [
            ("normal", [1.0, 2.0, 5.0, 10.0, 20.0, 50.0]),
            ("shear", [50.0, 70.0, 90.0, 110.0, 130.0, 150.0]),
        ] {
            for m in masses {
                let f = m * 1e-3 * 9.80665;
                let uv = if axis == "normal" {
                    r.bridges_uv(0.0, -f, p)
                } else {
                    r.bridges_uv(f, 0.0, p)
                };
                t += 1.0;
                writeln!(s, "{t},0,{axis},{p},0,0,0,0").unwrap();
                t += 1.0;
                writeln!(
                    s,
                    "{t},{m},{axis},{p},{},{},{},{}",
                    uv[0], uv[1], uv[2], uv[3]
                )
                .unwrap();
            }
        }
    }
    s
}

#[test]
fn fit_and_apply_follow_the_contract() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path();
    std::fs::write(p.join("cal.csv"), cal_csv(&[-1.0, 0.0, 1.0])).unwrap();
    let o = recoater(p, &["force", "fit", "cal.csv", "--out", "cal.json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cal: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p.join("cal.json")).unwrap()).unwrap();
    assert!(cal["id"].as_str().unwrap().starts_with("cal-"));
    assert_eq!(cal["thesis"].as_array().unwrap().len(), 6);

    let r = FlexureResponse::default();
    let uv = r.bridges_uv(0.5, -0.5, 0.0);
    let tiny = r.bridges_uv(0.0, -0.001, 0.0);
    std::fs::write(
        p.join("in.csv"),
        format!(
            "t_s,normal_left_uv,normal_right_uv,shear_left_uv,shear_right_uv\n0,{},{},{},{}\n1,{},{},{},{}\n",
            uv[0], uv[1], uv[2], uv[3], tiny[0], tiny[1], tiny[2], tiny[3]
        ),
    )
    .unwrap();
    let o = recoater(
        p,
        &[
            "force",
            "apply",
            "--cal",
            "cal.json",
            "in.csv",
            "--out",
            "forces.csv",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = std::fs::read_to_string(p.join("forces.csv")).unwrap();
    let mut lines = out.lines();
    assert_eq!(lines.next(), Some("fx_n,fz_n,position"));
    let row: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert!((row[0].parse::<f64>().unwrap() - 0.5).abs() < 1e-3, "{out}");
    assert!((row[1].parse::<f64>().unwrap() - 0.5).abs() < 1e-3, "{out}");
    assert!(row[2].parse::<f64>().unwrap().abs() < 1e-3, "{out}");
    assert!(
        lines.next().unwrap().ends_with(','),
        "a tiny load is not placed: {out}"
    );
}

#[test]
fn bad_and_singular_calibrations_exit_2() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path();
    std::fs::write(p.join("one.csv"), cal_csv(&[0.0])).unwrap();
    let o = recoater(p, &["force", "fit", "one.csv", "--out", "c.json"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("singular"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!p.join("c.json").exists());
    let head =
        "t_s,mass_g,axis,position,normal_left_uv,normal_right_uv,shear_left_uv,shear_right_uv\n";
    for (body, want) in [
        ("0,1,sideways,0,0,0,0,0\n", "bad.csv:2: column `axis`"),
        ("0,1,normal,2,0,0,0,0\n", "bad.csv:2: column `position`"),
        ("0,x,normal,0,0,0,0,0\n", "bad.csv:2: column `mass_g`"),
        (
            "1,1,normal,0,0,0,0,0\n0,1,normal,0,0,0,0,0\n",
            "bad.csv:3: column `t_s`",
        ),
    ] {
        std::fs::write(p.join("bad.csv"), format!("{head}{body}")).unwrap();
        let o = recoater(p, &["force", "fit", "bad.csv", "--out", "c.json"]);
        assert_eq!(o.status.code(), Some(2));
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains(want), "{e} should contain {want}");
    }
    std::fs::write(
        p.join("bad.csv"),
        "t_s,mass_g,axis,position,normal_left_uv\n",
    )
    .unwrap();
    let o = recoater(p, &["force", "fit", "bad.csv", "--out", "c.json"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad.csv:1: column `normal_right_uv`"));
}
