//! Two hosts of a cluster on one store: two `npf run ci` at once, each pid 1 of its own UTS and
//! PID namespace (so their pids are equal and only the host names differ), on one checkout.

mod common;

use std::process::{Command, Stdio};

#[test]
fn two_hosts_at_pid_1_run_ci_on_one_store_at_once_and_both_equal_the_lock() {
    let permitted = Command::new("unshare")
        .args(["--uts", "--pid", "--fork", "true"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !permitted {
        eprintln!("skipped: `unshare --uts --pid` is not permitted here (needs root)");
        return;
    }
    let dir = common::copy_project("shared-store");
    let store = dir.join("shared");
    let runners: Vec<_> = ["a", "b"]
        .iter()
        .map(|h| {
            Command::new("unshare")
                .args(["--uts", "--pid", "--fork", "sh", "-c"])
                .arg(format!(
                    "hostname npf-host-{h} && exec \"$NPF\" run ci --locked --no-report --store \"$STORE\""
                ))
                .env("NPF", env!("CARGO_BIN_EXE_npf"))
                .env("STORE", &store)
                .current_dir(&dir)
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for r in runners {
        let out = r.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "a runner failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let out = common::npf_ok(&dir, &["verify", "--store", store.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&out.stdout).contains(" 0 problems"));
    let left = std::fs::read_dir(store.join("tmp")).unwrap().count();
    assert_eq!(left, 0, "temp files left in the shared store");
}
