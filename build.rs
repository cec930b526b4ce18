//! Records the git commit the binary is built from (`FC4DFS_BUILD_COMMIT`; empty outside a
//! repository or without git), so that `fc4dfs bench` can say which code it measured even when
//! it runs in another checkout.

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let commit = git(&["rev-parse", "HEAD"]).unwrap_or_default();
    println!("cargo:rustc-env=FC4DFS_BUILD_COMMIT={commit}");
    println!("cargo:rerun-if-changed=build.rs");
    // a new commit moves HEAD or the branch it names (loose or packed); only files that exist
    // are watched (cargo reruns the script on every build for a missing one)
    let branch = git(&["symbolic-ref", "-q", "HEAD"]);
    let watched = ["HEAD", "packed-refs"]
        .into_iter()
        .map(str::to_string)
        .chain(branch);
    for name in watched {
        if let Some(path) = git(&["rev-parse", "--git-path", &name])
            && std::path::Path::new(&path).exists()
        {
            println!("cargo:rerun-if-changed={path}");
        }
    }
}
