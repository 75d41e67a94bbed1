//! Records what a dynamic plugin must share with the host: the compiler version and the
//! framework's source revision.
fn main() {
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let run = |cmd: &str, args: &[&str]| {
        std::process::Command::new(cmd)
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .and_then(|o| String::from_utf8(o.stdout).ok())
            .map(|s| s.trim().to_string())
    };
    let version = run(&rustc, &["--version"]).unwrap_or_else(|| "unknown rustc".into());
    println!("cargo:rustc-env=ICEMELT_RUSTC_VERSION={version}");
    let rev = run("git", &["rev-parse", "--short=12", "HEAD"]).unwrap_or_default();
    println!("cargo:rustc-env=ICEMELT_FRAMEWORK_REV={rev}");
    println!("cargo:rerun-if-env-changed=RUSTC");
    println!("cargo:rerun-if-changed=../.git/HEAD");
    println!("cargo:rerun-if-changed=../.git/refs/heads");
}
