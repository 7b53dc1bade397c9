//! `docs/cli-reference.md` is the `--help` of every command and subcommand, generated from clap:
//! this test regenerates it and fails when the committed page differs, so the docs cannot drift.
//! `COTBUS_BLESS=1 cargo nextest run --release -p cotbus-e2e --test cli_reference` rewrites it.

use std::path::Path;

fn help(path: &[&str]) -> String {
    let out = cotbus_e2e::cotbus().args(path).arg("--help").output().unwrap();
    assert!(out.status.success(), "cotbus {} --help failed", path.join(" "));
    // Defaults that name files of the checkout (the shipped assets) show where it is: written
    // as <repo>, the page is the same in every clone.
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().display().to_string();
    String::from_utf8(out.stdout)
        .unwrap()
        .replace(&format!("{root}/ipc_schema/../"), "<repo>/")
        .replace(&root, "<repo>")
}

/// The subcommands a help text lists (its `Commands:` section, `help` aside).
fn subcommands(text: &str) -> Vec<String> {
    text.lines()
        .skip_while(|l| l.trim() != "Commands:")
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .filter(|c| c != "help")
        .collect()
}

fn page() -> String {
    let mut out = String::from(
        "# cotbus command reference\n\nGenerated from the CLI's own `--help` (a test checks that this page matches \
         the build; `COTBUS_BLESS=1` regenerates it). Records, `--json` and cotbus.toml: [cli.md](cli.md).\n",
    );
    let mut stack: Vec<Vec<String>> = vec![vec![]];
    while let Some(path) = stack.pop() {
        let args: Vec<&str> = path.iter().map(String::as_str).collect();
        let text = help(&args);
        out.push_str(&format!(
            "\n## `cotbus{}{}`\n\n```text\n{}```\n",
            if path.is_empty() { "" } else { " " },
            path.join(" "),
            text
        ));
        // Depth-first in the order the help lists them.
        for sub in subcommands(&text).into_iter().rev() {
            let mut next = path.clone();
            next.push(sub);
            stack.push(next);
        }
    }
    out
}

#[test]
fn the_command_reference_matches_the_build() {
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/cli-reference.md");
    let generated = page();
    if std::env::var_os("COTBUS_BLESS").is_some() {
        std::fs::write(&file, &generated).unwrap();
        return;
    }
    let committed = std::fs::read_to_string(&file).unwrap_or_default();
    assert!(
        committed == generated,
        "docs/cli-reference.md is not the build's --help; regenerate it with COTBUS_BLESS=1 (first differing line: {:?})",
        committed.lines().zip(generated.lines()).find(|(a, b)| a != b)
    );
}
