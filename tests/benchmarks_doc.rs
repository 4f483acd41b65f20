//! BENCHMARKS.md against the JSON its tables come from, and the `relax bench --png` charts.
//!
//! The tables between `<!-- table: NAME -->` and `<!-- end -->` are rendered by
//! scripts/benchmarks.py from the commands' JSON under benchmarks/; `--check` fails naming a
//! table that differs. `python3 scripts/benchmarks.py` rewrites them.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn script(args: &[&str]) -> Output {
    Command::new("python3")
        .arg(Path::new(ROOT).join("scripts/benchmarks.py"))
        .args(args)
        .output()
        .expect("python3 runs (the script needs only its standard library)")
}

fn text(out: &Output) -> String {
    format!(
        "status {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// A scratch folder of this test's own.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("relax-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

#[test]
fn every_table_matches_its_json() {
    let out = script(&["--check"]);
    assert!(out.status.success(), "{}", text(&out));
}

#[test]
fn a_table_edited_by_hand_is_named() {
    // GIVEN BENCHMARKS.md with one figure of the decision table changed
    let doc = std::fs::read_to_string(Path::new(ROOT).join("BENCHMARKS.md")).unwrap();
    let start = doc
        .find("<!-- table: decision -->")
        .expect("decision table");
    let row = start
        + doc[start..]
            .find("| scan -> setpoint")
            .expect("its first row");
    let end = row + doc[row..].find('\n').unwrap();
    let edited = format!(
        "{}| scan -> setpoint | 1 | 1 us | 1 us | 1 ms |{}",
        &doc[..row],
        &doc[end..]
    );
    let dir = scratch("benchmarks-doc");
    let copy = dir.join("BENCHMARKS.md");
    std::fs::write(&copy, &edited).unwrap();
    let bench = Path::new(ROOT).join("benchmarks");
    // WHEN it is checked THEN it fails naming that table and no other
    let (status, out) = check(&copy, &bench);
    assert_eq!(status, Some(1), "{out}");
    assert!(out.contains("table decision differs"), "{out}");
    assert_eq!(out.matches(" differs from ").count(), 1, "{out}");
    // AND rewriting it restores the page
    let out = script(&[
        "--doc",
        copy.to_str().unwrap(),
        "--dir",
        bench.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(std::fs::read_to_string(&copy).unwrap(), doc);
    std::fs::remove_dir_all(&dir).ok();
}

/// `--check` of the page `doc` against the JSON in `dir`: its exit status and its stderr.
fn check(doc: &Path, dir: &Path) -> (Option<i32>, String) {
    let (doc, dir) = (doc.to_str().unwrap(), dir.to_str().unwrap());
    let out = script(&["--check", "--doc", doc, "--dir", dir]);
    (out.status.code(), text(&out))
}

#[test]
fn a_missing_json_file_or_marker_is_an_error_naming_it() {
    let dir = scratch("benchmarks-missing");
    let (status, out) = check(&Path::new(ROOT).join("BENCHMARKS.md"), &dir);
    assert_eq!(status, Some(1), "{out}");
    assert!(out.contains("cannot read"), "{out}");
    let page = dir.join("BENCHMARKS.md");
    let one_table = "# Benchmarks\n\n<!-- table: decision -->\n<!-- end -->\n";
    std::fs::write(&page, one_table).unwrap();
    let (status, out) = check(&page, &Path::new(ROOT).join("benchmarks"));
    assert_eq!(status, Some(1), "{out}");
    assert!(out.contains("no marker for table(s) eval-paper"), "{out}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bench_env_draws_its_chart_to_a_png() {
    // GIVEN a short `relax bench env` with --png
    let dir = scratch("bench-env-png");
    let png = dir.join("env.png");
    let out = Command::new(env!("CARGO_BIN_EXE_relax"))
        .args([
            "bench", "env", "--beams", "8,36", "--steps", "300", "--runs", "1", "--png",
        ])
        .arg(&png)
        .output()
        .expect("relax runs");
    assert!(out.status.success(), "{}", text(&out));
    // THEN the file is a PNG of the chart's size, with the curves' ink inside the frame
    let bytes = std::fs::read(&png).expect("the PNG is written");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let img = image::load_from_memory(&bytes)
        .expect("a valid PNG")
        .to_rgb8();
    assert_eq!(img.dimensions(), (960, 600));
    // The curves inside the plot area (left of the legend, within the frame's margins for the
    // widest labels this run can print). Three curves, but a run this short may draw them on
    // top of each other: its CPU time can read as its wall-clock time.
    let curves = &relax::sim::render::CHART_COLOURS[..3];
    let drawn = (48..540)
        .flat_map(|y| (90..660).map(move |x| (x, y)))
        .filter(|&(x, y)| curves.contains(&img.get_pixel(x, y).0))
        .count();
    assert!(drawn > 200, "{drawn} pixels of the curves in the plot area");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains(&format!("wrote {}", png.display())),
        "{stdout}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
