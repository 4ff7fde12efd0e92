//! Script errors carry file:line:column; --set values are visible; cancellation works.

use std::time::{Duration, Instant};

use qobm_core::progress::Job;
use qobm_script::{parse_set, ErrorKind, Runtime};

#[test]
fn throw_reports_file_line_column() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("fails.rhai");
    std::fs::write(
        &p,
        "let a = 1;\nlet b = 2;\nif a < b {\n    throw \"a is smaller\";\n}\n",
    )
    .unwrap();
    let e = Runtime::new()
        .run_file(&p, &[], &Job::silent())
        .unwrap_err();
    assert_eq!(e.to_string(), format!("{}:4:5: a is smaller", p.display()));
}

#[test]
fn error_inside_a_script_function_points_into_the_function() {
    let src = "fn inner(x) {\n    x + nope\n}\nfn outer(x) { inner(x) }\nlet y = outer(1);\n";
    let e = Runtime::new()
        .run_source("nested.rhai", src, &[], &Job::silent())
        .unwrap_err();
    assert_eq!((e.line, e.column), (Some(2), Some(9)), "{e}");
    assert!(e.message.contains("nope"), "{e}");
    let text = e.to_string();
    assert!(
        text.contains("in call to 'outer' at nested.rhai:5:9"),
        "{text}"
    );
    assert!(
        text.contains("in call to 'inner' at nested.rhai:4:15"),
        "{text}"
    );
}

#[test]
fn syntax_error_has_position() {
    let e = Runtime::new()
        .run_source(
            "syn.rhai",
            "let a = 1;\nlet b = (a + ;\n",
            &[],
            &Job::silent(),
        )
        .unwrap_err();
    assert_eq!(e.kind, ErrorKind::Syntax);
    assert_eq!(e.line, Some(2), "{e}");
    assert!(e.to_string().starts_with("syn.rhai:2:"), "{e}");
}

#[test]
fn primitive_called_with_wrong_argument_types() {
    let e = Runtime::new()
        .run_source(
            "t.rhai",
            "let x = 1;\nlet v = zeros(3);",
            &[],
            &Job::silent(),
        )
        .unwrap_err();
    assert_eq!((e.line, e.column), (Some(2), Some(9)), "{e}");
    assert!(e.message.contains("zeros"), "{e}");
}

#[test]
fn set_values_are_constants_with_parsed_types() {
    let sets: Vec<_> = ["n=3", "alpha=0.5", "flag=true", "name=bead", "quoted=\"7\""]
        .iter()
        .map(|s| parse_set(s).unwrap())
        .collect();
    let src = r#"
        if type_of(n) != "i64" { throw "n: " + type_of(n); }
        if type_of(alpha) != "f64" { throw "alpha: " + type_of(alpha); }
        if flag != true { throw "flag"; }
        if name != "bead" { throw "name"; }
        if quoted != "7" { throw "quoted"; }
        if params.n != 3 { throw "params"; }
        if param("alpha", 1.0) != 0.5 { throw "param given"; }
        if param("missing", 42) != 42 { throw "param default"; }
        n * 10
    "#;
    let r = Runtime::new()
        .run_source("sets.rhai", src, &sets, &Job::silent())
        .unwrap();
    assert_eq!(r.value.as_int().unwrap(), 30);
    assert_eq!(r.provenance.parameters["alpha"], serde_json::json!(0.5));
    // constants cannot be reassigned
    let e = Runtime::new()
        .run_source("sets.rhai", "n = 4;", &sets, &Job::silent())
        .unwrap_err();
    assert!(e.to_string().contains('n'), "{e}");
}

#[test]
fn malformed_set_is_rejected() {
    assert!(parse_set("novalue").is_err());
    assert!(parse_set("1abc=2").is_err());
    assert!(parse_set("a-b=2").is_err());
    assert_eq!(
        parse_set("out=a=b").unwrap(),
        ("out".to_string(), "a=b".to_string())
    );
}

#[test]
fn cancel_stops_a_running_script() {
    let job = Job::silent();
    let j = job.clone();
    let t = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(200));
        j.cancel();
    });
    let t0 = Instant::now();
    let e = Runtime::new()
        .run_source("loop.rhai", "let i = 0;\nloop { i += 1; }", &[], &job)
        .unwrap_err();
    t.join().unwrap();
    assert_eq!(e.kind, ErrorKind::Cancelled, "{e}");
    assert!(t0.elapsed() < Duration::from_secs(10));
}
