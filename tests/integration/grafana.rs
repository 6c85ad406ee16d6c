//! `deploy/grafana/zmpc.json` is a Grafana dashboard that names only metrics the server
//! exports: every `zmpc_…` name in its queries is in a real server's `GET /metrics`.

use std::collections::BTreeSet;

use zmpc_tests::{TempDir, deploy_file, http, start_server, within};

/// Every `expr` of the dashboard's panels and variables.
fn expressions(value: &serde_json::Value, found: &mut Vec<String>) {
    match value {
        serde_json::Value::Object(map) => {
            for (key, inner) in map {
                match (key.as_str(), inner) {
                    ("expr" | "definition", serde_json::Value::String(text)) => found.push(text.clone()),
                    _ => expressions(inner, found),
                }
            }
        }
        serde_json::Value::Array(items) => items.iter().for_each(|item| expressions(item, found)),
        _ => {}
    }
}

/// The `zmpc_…` identifiers in a query.
fn metric_names(expr: &str) -> impl Iterator<Item = &str> {
    expr.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
        .filter(|word| word.starts_with("zmpc_"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_grafana_dashboard_names_only_exported_metrics() {
    let text = std::fs::read_to_string(deploy_file("grafana/zmpc.json")).expect("deploy/grafana/zmpc.json");
    let dashboard: serde_json::Value = serde_json::from_str(&text).expect("valid JSON");
    assert_eq!(dashboard["uid"], "zmpc-service");
    let panels = dashboard["panels"].as_array().expect("panels");
    assert!(panels.len() >= 6);
    let mut exprs = Vec::new();
    expressions(&dashboard, &mut exprs);
    let used: BTreeSet<&str> = exprs.iter().flat_map(|expr| metric_names(expr)).collect();
    for family in [
        "zmpc_steps_total",
        "zmpc_errors_total",
        "zmpc_solve_seconds_bucket",
        "zmpc_step_handling_seconds_bucket",
        "zmpc_sessions",
        "zmpc_session_cpu_seconds_total",
    ] {
        assert!(used.contains(family), "the dashboard shows {family}");
    }

    let data = TempDir::new("grafana");
    let server = start_server(data.path(), None).await;
    // A session, so that the per-session series are written.
    let (status, _) = http(server.http, "PUT", "/api/v1/sessions/cart", Some(b"{}"), None).await;
    assert_eq!(status, 201);
    let (status, metrics) = http(server.http, "GET", "/metrics", None, None).await;
    assert_eq!(status, 200);
    let metrics = String::from_utf8(metrics).expect("text");
    // The series the server writes: `name{labels} value` or `name value`.
    let exported: BTreeSet<&str> = metrics
        .lines()
        .filter(|line| !line.starts_with('#') && !line.is_empty())
        .filter_map(|line| line.split(['{', ' ']).next())
        .collect();
    for name in &used {
        assert!(
            exported.contains(name),
            "{name} is not exported; the server writes {exported:?}"
        );
    }
    within(20.0, server.server.shutdown()).await;
}
