//! docs/cli.md against the binaries' clap definitions.
//!
//! The page's reference part (everything after [`MARKER`]) is each command's `--help`, walked
//! from `relaxd --help` and `relax --help` down every subcommand: it must be exactly what the
//! binaries print, so every command and flag is documented and nothing documented is gone.
//! `RELAX_UPDATE_DOCS=1 cargo test --release --test cli_doc` rewrites it. The hand-written part
//! above may only name flags that exist, and its exit-status tables must list what each
//! binary's `--help` lists.

use std::collections::BTreeSet;
use std::process::Command;

const DOC: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/cli.md");
const MARKER: &str = "<!-- Generated from the binaries' --help by tests/cli_doc.rs: edit the clap definitions, then run RELAX_UPDATE_DOCS=1 cargo test --release --test cli_doc -->";

fn bin(name: &str) -> &'static str {
    match name {
        "relax" => env!("CARGO_BIN_EXE_relax"),
        "relaxd" => env!("CARGO_BIN_EXE_relaxd"),
        other => panic!("no binary {other}"),
    }
}

/// `path --help` (path[0] is the binary), trailing spaces trimmed.
fn help(path: &[String]) -> String {
    let out = Command::new(bin(&path[0]))
        .args(&path[1..])
        .arg("--help")
        .output()
        .expect("binary runs");
    assert!(out.status.success(), "{path:?} --help failed");
    let text = String::from_utf8(out.stdout).expect("utf-8 help");
    let mut lines: Vec<&str> = text.lines().map(str::trim_end).collect();
    while lines.last().is_some_and(|l| l.is_empty()) {
        lines.pop();
    }
    lines.join("\n") + "\n"
}

/// The subcommands a help text lists under `Commands:` (without `help`).
fn subcommands(help: &str) -> Vec<String> {
    help.lines()
        .skip_while(|l| *l != "Commands:")
        .skip(1)
        .take_while(|l| !l.is_empty())
        .filter_map(|l| {
            // An entry's name is indented by two; a wrapped description by more.
            let name = l.strip_prefix("  ")?;
            (!name.starts_with(' ')).then(|| name.split_whitespace().next().unwrap().to_string())
        })
        .filter(|n| n != "help")
        .collect()
}

/// Every command path of both binaries with its help, depth first.
fn commands() -> Vec<(Vec<String>, String)> {
    fn walk(path: Vec<String>, out: &mut Vec<(Vec<String>, String)>) {
        let h = help(&path);
        let subs = subcommands(&h);
        out.push((path.clone(), h));
        for s in subs {
            let mut p = path.clone();
            p.push(s);
            walk(p, out);
        }
    }
    let mut out = Vec::new();
    walk(vec!["relaxd".into()], &mut out);
    walk(vec!["relax".into()], &mut out);
    out
}

/// The long flags a help text lists under `Options:`.
fn flags(help: &str) -> BTreeSet<String> {
    help.lines()
        .filter_map(|l| {
            let t = l.trim_start();
            let t = t
                .strip_prefix("-h, ")
                .or(t.strip_prefix("-V, "))
                .unwrap_or(t);
            let f = t.strip_prefix("--")?;
            let name: String = f
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
                .collect();
            // An option line is indented; a flag named inside a description is not a line start.
            (l.starts_with("  ") && !name.is_empty()).then(|| format!("--{name}"))
        })
        .collect()
}

fn reference() -> String {
    let mut s = String::new();
    for (path, h) in commands() {
        s.push_str(&format!("\n### `{}`\n\n```text\n{h}```\n", path.join(" ")));
    }
    s
}

fn page() -> (String, String) {
    let doc = std::fs::read_to_string(DOC).expect("docs/cli.md");
    let (hand, generated) = doc
        .split_once(MARKER)
        .unwrap_or_else(|| panic!("docs/cli.md has no marker line {MARKER}"));
    (hand.to_string(), generated.to_string())
}

#[test]
fn the_reference_is_every_commands_help() {
    let (hand, generated) = page();
    let want = reference();
    if std::env::var_os("RELAX_UPDATE_DOCS").is_some() {
        std::fs::write(DOC, format!("{hand}{MARKER}\n{want}")).expect("write docs/cli.md");
        return;
    }
    let got = generated.strip_prefix('\n').unwrap_or(&generated);
    if got != want {
        let first = got
            .lines()
            .zip(want.lines())
            .position(|(a, b)| a != b)
            .unwrap_or(got.lines().count().min(want.lines().count()));
        panic!(
            "docs/cli.md's reference is not the binaries' --help (first difference at its line {}: \
             {:?} in the page, {:?} printed). Run RELAX_UPDATE_DOCS=1 cargo test --release --test cli_doc",
            first + 1,
            got.lines().nth(first),
            want.lines().nth(first)
        );
    }
}

#[test]
fn the_walk_finds_every_command_and_its_flags() {
    // The walk itself, so a change in clap's layout cannot empty the reference unnoticed.
    let cmds = commands();
    let names: Vec<String> = cmds.iter().map(|(p, _)| p.join(" ")).collect();
    for want in [
        "relaxd",
        "relaxd check",
        "relax",
        "relax sim",
        "relax eval",
        "relax plan",
        "relax map",
        "relax train",
        "relax bench",
        "relax bench plan",
        "relax bench slam",
        "relax bench env",
        "relax bench decision",
    ] {
        assert!(names.iter().any(|n| n == want), "{want} not in {names:?}");
    }
    let sim = &cmds
        .iter()
        .find(|(p, _)| p.join(" ") == "relax sim")
        .unwrap()
        .1;
    let f = flags(sim);
    for want in [
        "--lockstep",
        "--survey",
        "--circuit",
        "--json",
        "--px4-param",
        "--help",
    ] {
        assert!(f.contains(want), "{want} not in {f:?}");
    }
}

#[test]
fn the_hand_written_part_names_only_flags_that_exist() {
    let (hand, _) = page();
    let mut known = BTreeSet::new();
    for (_, h) in commands() {
        known.extend(flags(&h));
    }
    let mut unknown = BTreeSet::new();
    for (i, _) in hand.match_indices("--") {
        let name: String = hand[i + 2..]
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
            .collect();
        // Not a flag: `-->` closing a comment, a table's `|---|`; cargo's flags are cargo's.
        if !name.starts_with(|c: char| c.is_ascii_lowercase())
            || ["release", "test", "bins", "profile"].contains(&name.as_str())
        {
            continue;
        }
        let flag = format!("--{name}");
        if !known.contains(&flag) {
            unknown.insert(flag);
        }
    }
    assert!(
        unknown.is_empty(),
        "docs/cli.md names flags no command has: {unknown:?}"
    );
}

/// The numbers opening the rows of the table under `heading` (`| 3 | ...`).
fn table_statuses(hand: &str, heading: &str) -> Vec<u8> {
    let start = hand
        .find(heading)
        .unwrap_or_else(|| panic!("docs/cli.md has no {heading:?}"));
    hand[start..]
        .lines()
        .skip(1)
        .skip_while(|l| !l.starts_with('|'))
        .take_while(|l| l.starts_with('|'))
        .filter_map(|l| l.split('|').nth(1)?.trim().parse().ok())
        .collect()
}

/// The numbers opening the items of an `Exit status: 0 ..., 1 ...` list in a help text.
fn help_statuses(list: &str) -> Vec<u8> {
    list.split([',', ':'])
        .filter_map(|item| item.split_whitespace().next()?.parse().ok())
        .collect()
}

#[test]
fn the_exit_status_tables_are_the_helps_lists() {
    let (hand, _) = page();
    let relax = help(&["relax".into()]);
    let list = relax
        .split_once("Exit status:")
        .expect("relax --help lists exit statuses")
        .1;
    assert_eq!(
        table_statuses(&hand, "### relax exit statuses"),
        help_statuses(list)
    );
    let relaxd = help(&["relaxd".into()]);
    let (flight, check) = relaxd
        .split_once("Exit status:")
        .expect("relaxd --help lists exit statuses")
        .1
        .split_once("relaxd check:")
        .expect("and the check's");
    let flight = flight
        .split_once("The systemd unit")
        .map_or(flight, |(f, _)| f);
    assert_eq!(
        table_statuses(&hand, "### relaxd exit statuses"),
        help_statuses(flight)
    );
    assert_eq!(
        table_statuses(&hand, "### relaxd check exit statuses"),
        help_statuses(check)
    );
}
