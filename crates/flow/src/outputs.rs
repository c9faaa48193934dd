//! What a stage declares it writes, and the check the runner makes after every run: a node
//! publishes exactly its declared outputs, so a stage that forgets a file or leaves a stray one
//! fails by name instead of handing its users a silently different artifact.

use std::borrow::Cow;
use std::collections::BTreeSet;

use anyhow::{bail, Result};

/// One entry of a stage's declared outputs (paths relative to its output folder, `/`-separated).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Output {
    /// A file the stage always writes.
    File(Cow<'static, str>),
    /// A file the stage writes in some configurations only (an optional head).
    Optional(Cow<'static, str>),
    /// Any number of files matching a pattern: `*` matches within one path segment, and a final
    /// `**` segment matches one or more segments below.
    Files(Cow<'static, str>),
}

/// A file the stage always writes.
pub const fn file(path: &'static str) -> Output {
    Output::File(Cow::Borrowed(path))
}
/// A file the stage writes in some configurations only.
pub const fn optional(path: &'static str) -> Output {
    Output::Optional(Cow::Borrowed(path))
}
/// Zero or more files matching `pattern`.
pub const fn files(pattern: &'static str) -> Output {
    Output::Files(Cow::Borrowed(pattern))
}

impl Output {
    fn pattern(&self) -> &str {
        match self {
            Output::File(p) | Output::Optional(p) | Output::Files(p) => p,
        }
    }
    fn matches(&self, rel: &str) -> bool {
        match self {
            Output::File(p) | Output::Optional(p) => p == rel,
            Output::Files(p) => glob_matches(p, rel),
        }
    }
}

impl std::fmt::Display for Output {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Output::File(p) | Output::Files(p) => f.write_str(p),
            Output::Optional(p) => write!(f, "{p} (optional)"),
        }
    }
}

/// Checks that `written` holds every required file of `declared` and nothing it does not
/// declare. `who` names the stage or command in the error.
pub fn check(who: &str, declared: &[Output], written: &BTreeSet<String>) -> Result<()> {
    for d in declared {
        if let Output::File(p) = d {
            if !written.contains(p.as_ref()) {
                bail!(
                    "{who} did not write the declared output `{p}` (it wrote: {})",
                    list(written.iter())
                );
            }
        }
    }
    if let Some(extra) = written
        .iter()
        .find(|w| !declared.iter().any(|d| d.matches(w)))
    {
        bail!(
            "{who} wrote `{extra}`, which is not a declared output (declared: {})",
            list(declared.iter().map(|d| d.to_string()))
        );
    }
    Ok(())
}

/// Refuses declarations that could never be checked: empty, absolute or `..` paths, and
/// wildcards outside a `files` pattern.
pub fn validate(declared: &[Output]) -> Result<()> {
    for d in declared {
        let p = d.pattern();
        if p.is_empty() || p.starts_with('/') || p.split('/').any(|c| c.is_empty() || c == "..") {
            bail!("declared output `{p}` is not a relative path inside the output folder");
        }
        if !matches!(d, Output::Files(_)) && p.contains('*') {
            bail!("declared output `{p}` has a wildcard: declare it with `files`");
        }
        if let Output::Files(p) = d {
            if p.split('/').rev().skip(1).any(|c| c == "**") {
                bail!("declared output `{p}`: `**` may only be the last segment");
            }
        }
    }
    Ok(())
}

fn list<S: AsRef<str>>(items: impl Iterator<Item = S>) -> String {
    let v: Vec<String> = items.map(|s| s.as_ref().to_string()).collect();
    if v.is_empty() {
        "nothing".to_string()
    } else {
        v.join(", ")
    }
}

fn glob_matches(pattern: &str, rel: &str) -> bool {
    let pat: Vec<&str> = pattern.split('/').collect();
    let path: Vec<&str> = rel.split('/').collect();
    if pat.last() == Some(&"**") {
        let head = &pat[..pat.len() - 1];
        return path.len() > head.len()
            && head.iter().zip(&path).all(|(p, s)| segment_matches(p, s));
    }
    pat.len() == path.len() && pat.iter().zip(&path).all(|(p, s)| segment_matches(p, s))
}

/// `*` matches any run of characters within one segment.
fn segment_matches(pattern: &str, segment: &str) -> bool {
    let mut parts = pattern.split('*');
    let first = parts.next().unwrap_or("");
    let Some(mut rest) = segment.strip_prefix(first) else {
        return false;
    };
    let parts: Vec<&str> = parts.collect();
    let Some((last, middle)) = parts.split_last() else {
        return rest.is_empty(); // no `*`: the whole segment must equal the pattern
    };
    for m in middle {
        match rest.find(m) {
            Some(i) => rest = &rest[i + m.len()..],
            None => return false,
        }
    }
    rest.len() >= last.len() && rest.ends_with(last)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(files: &[&str]) -> BTreeSet<String> {
        files.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn a_star_matches_within_one_segment_only() {
        assert!(glob_matches("fields/*.npy", "fields/r_0.npy"));
        assert!(glob_matches("fields/*.npy", "fields/.npy"));
        assert!(!glob_matches("fields/*.npy", "fields/a/b.npy"));
        assert!(!glob_matches("fields/*.npy", "fields/r_0.png"));
        assert!(glob_matches("masks/*_*.png", "masks/r_0_book.png"));
        assert!(!glob_matches("masks/*_*.png", "masks/r0book.png"));
        assert!(glob_matches("*", "scene.ron"));
        assert!(!glob_matches("*", "meshes/a.obj"));
        assert!(glob_matches("a*a", "aa"));
        assert!(!glob_matches("a*a", "a"));
    }

    #[test]
    fn a_final_double_star_matches_anything_below_but_not_the_folder_itself() {
        assert!(glob_matches("meshes/**", "meshes/a.obj"));
        assert!(glob_matches("meshes/**", "meshes/sub/b.obj"));
        assert!(!glob_matches("meshes/**", "meshes"));
        assert!(!glob_matches("meshes/**", "other/a.obj"));
    }

    #[test]
    fn a_missing_required_file_and_a_stray_file_are_each_named() {
        let declared = [
            file("plans.json"),
            optional("head.json"),
            files("views/*.png"),
        ];
        check("stage `p`", &declared, &set(&["plans.json", "views/a.png"])).unwrap();
        check("stage `p`", &declared, &set(&["plans.json", "head.json"])).unwrap();
        let e = check("stage `p`", &declared, &set(&["views/a.png"])).unwrap_err();
        assert_eq!(
            e.to_string(),
            "stage `p` did not write the declared output `plans.json` (it wrote: views/a.png)"
        );
        let e = check(
            "stage `p`",
            &declared,
            &set(&["plans.json", "views/a/b.png"]),
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "stage `p` wrote `views/a/b.png`, which is not a declared output \
             (declared: plans.json, head.json (optional), views/*.png)"
        );
    }

    #[test]
    fn declarations_that_cannot_be_checked_are_refused() {
        for bad in [
            file(""),
            file("/abs"),
            file("a/../b"),
            file("a*.json"),
            files("**/x"),
        ] {
            assert!(
                validate(std::slice::from_ref(&bad)).is_err(),
                "{bad:?} was accepted"
            );
        }
        validate(&[file("a/b.json"), files("x/**"), files("*.npy")]).unwrap();
    }
}
