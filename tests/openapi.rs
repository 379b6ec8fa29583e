//! The OpenAPI document served by a real daemon: every route the daemon
//! answers is in it, everything in it is answered, and docs/api.md lists
//! exactly the same endpoints.

mod common;

use std::collections::BTreeSet;

use common::Daemon;
use serde_json::Value;

const METHODS: [&str; 5] = ["get", "post", "put", "delete", "patch"];

/// (METHOD, path) of every operation in the document.
fn operations(doc: &Value) -> BTreeSet<(String, String)> {
    let mut out = BTreeSet::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for m in METHODS {
            if item.get(m).is_some() {
                out.insert((m.to_uppercase(), path.clone()));
            }
        }
    }
    out
}

/// (METHOD, path) of every endpoint docs/api.md names in `METHOD /path`
/// form (query strings dropped).
fn documented() -> BTreeSet<(String, String)> {
    let text = std::fs::read_to_string(common::root().join("docs/api.md")).unwrap();
    let mut out = BTreeSet::new();
    for piece in text.split('`').skip(1).step_by(2) {
        let mut words = piece.split_whitespace();
        let (Some(m), Some(p)) = (words.next(), words.next()) else {
            continue;
        };
        if METHODS.contains(&m.to_lowercase().as_str()) && p.starts_with('/') {
            let p = p.split('?').next().unwrap();
            out.insert((m.to_string(), p.to_string()));
        }
    }
    out
}

#[test]
fn the_document_lists_every_route_and_the_docs_agree() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start(dir.path(), 5.0);
    let r = d.get("/api/v1/openapi.json");
    assert_eq!(r.status(), 200);
    let doc: Value = r.json().unwrap();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."), "{doc}");
    let ops = operations(&doc);
    assert!(ops.len() >= 30, "{ops:?}");

    // Every operation has a summary and its id parameters declared.
    for (path, item) in doc["paths"].as_object().unwrap() {
        for m in METHODS {
            let Some(op) = item.get(m) else { continue };
            assert!(op["summary"].is_string(), "{m} {path} has no summary");
            assert!(op["responses"].as_object().is_some_and(|r| !r.is_empty()));
            if path.contains("{id}") {
                let params = op["parameters"].as_array().expect("parameters");
                assert!(
                    params
                        .iter()
                        .any(|p| p["name"] == "id" && p["in"] == "path"),
                    "{m} {path}"
                );
            }
        }
    }

    // Every path in the document is routed: a method no route takes gets
    // 405 from a routed path, and the fallback's 404 from anything else —
    // so this checks the router without running any handler.
    let client = reqwest::blocking::Client::new();
    let probe = |path: &str| {
        let concrete = path.replace("{id}", "1");
        client
            .request(reqwest::Method::OPTIONS, d.url(&concrete))
            .send()
            .unwrap()
            .status()
            .as_u16()
    };
    assert_eq!(
        probe("/api/v1/no-such-thing"),
        404,
        "the probe tells the two apart"
    );
    for (_, path) in &ops {
        assert_eq!(probe(path), 405, "{path} is in the document but not routed");
    }

    // Every route of the daemon is in the document: the routes the docs
    // name (an independent list, kept by hand) are all routed and all in
    // the document, and the document has nothing the docs do not name.
    let docs = documented();
    for (m, path) in &docs {
        assert_eq!(
            probe(path),
            405,
            "docs/api.md names {m} {path}, which is not routed"
        );
    }
    let missing: Vec<_> = docs.difference(&ops).collect();
    let undocumented: Vec<_> = ops.difference(&docs).collect();
    assert!(
        missing.is_empty(),
        "routed and documented but not in the OpenAPI document: {missing:?}"
    );
    assert!(
        undocumented.is_empty(),
        "in the OpenAPI document but not in docs/api.md: {undocumented:?}"
    );

    // The route table is only built through the documented path.
    let http = common::root().join("src/http");
    let files: Vec<_> = std::fs::read_dir(&http)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "rs"))
        .collect();
    assert!(files.len() > 1, "the HTTP layer's files: {files:?}");
    for f in files {
        let src = std::fs::read_to_string(&f).unwrap();
        assert!(
            !src.contains(".route("),
            "{}: a route added outside `routes!` would miss the document",
            f.display()
        );
    }

    // Request bodies carry their schemas.
    let recoat = &doc["paths"]["/api/v1/recoats"]["post"]["requestBody"];
    assert!(recoat.to_string().contains("RecoatRequest"), "{recoat}");
    let schema = &doc["components"]["schemas"]["RecoatRequest"];
    let required: Vec<&str> = schema["required"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert!(
        required.contains(&"velocity_mm_s") && required.contains(&"layer_um"),
        "{schema}"
    );
}
