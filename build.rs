//! Embeds the build's git commit (`DYNAMITE_BUILD`, with `-dirty` when tracked files differ from
//! it) so that every metrics line says which code produced it.

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let build = match git(&["rev-parse", "--short=12", "HEAD"]) {
        Some(commit) => {
            let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
            format!("{commit}{}", if dirty { "-dirty" } else { "" })
        }
        None => "unknown".to_string(),
    };
    println!("cargo:rustc-env=DYNAMITE_BUILD={build}");
    // A commit moves HEAD's ref and rewrites the index; an edit touches one of the crates.
    for path in [
        ".git/HEAD",
        ".git/index",
        "src",
        "sim",
        "policy",
        "learner",
        "proto",
        "bus",
        "actor",
        "evaluator",
        "presets",
    ] {
        println!("cargo:rerun-if-changed={path}");
    }
}
