//! The Python package's pytest suite (`python/tests`), run against the `icemelt` package
//! installed from this checkout (`pip install ./python`) and this build's CLI.

use std::process::Command;

use crate::common::{python_package_available, root};

/// The installed package must be built from this checkout: a stale wheel would test old code.
fn installed_revision() -> String {
    let out = Command::new("python3")
        .args([
            "-c",
            "import icemelt; print(icemelt.__git_revision__ or '')",
        ])
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

#[test]
fn the_python_suite_passes_on_the_package_built_from_this_checkout() {
    if !python_package_available() {
        return;
    }
    let ours = icemelt::git_revision().unwrap_or_default();
    let theirs = installed_revision();
    assert_eq!(
        theirs, ours,
        "the installed icemelt Python package was built from revision '{theirs}', this checkout is '{ours}': reinstall it (pip install ./python)"
    );
    let status = Command::new("python3")
        .current_dir(root())
        .args([
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "python/tests",
        ])
        .env("ICEMELT_CLI", env!("CARGO_BIN_EXE_icemelt"))
        // The plugin this binary's plugin tests built (debug): the suite would otherwise
        // build it again in release, which compiles the stages once more.
        .env(
            "ICEMELT_HAIR_DRYER",
            crate::plugins::lib("icemelt_plugin_hair_dryer"),
        )
        .status()
        .expect("python3 runs");
    assert!(status.success(), "the Python suite failed (output above)");
}
