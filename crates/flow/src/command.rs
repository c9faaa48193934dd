//! Command steps: an outside program (a Python script, a segmenter, a plotting tool) as a step.
//!
//! ```ron
//! "summary": (
//!     cmd: ["python3", "scripts/summary.py", "{in.field}/field.npy", "{out}/summary.json", "--k={params.k}"],
//!     inputs: { "field": "navfn" },
//!     outputs: ["summary.json"],
//!     params: { "k": 3 },
//!     code: ["scripts/summary.py"],   // optional: literal arguments naming project files count too
//!     env: ["LANG"],                  // optional: variables passed through besides PATH
//! ),
//! ```
//!
//! A command step is keyed like a built-in stage: its canonical params hold the command line, the
//! declared outputs, the environment allow-list, its params and the blake3 of every code file, so
//! editing the script or any of these re-runs it and its dependents. Environment *values* do not
//! enter the key (they are the machine's, like the thread count).
//!
//! It runs with the pipeline's directory as working directory (so `scripts/x.py` resolves), an
//! environment of only the allowed variables, its inputs copied read-only into a scratch folder
//! (`{in.SLOT}` is that folder: the upstream node's files under their names), and `{out}` the
//! staging folder that the runner publishes atomically. It must write exactly the declared
//! outputs. Its stdout and stderr go to the node log; a failure shows the last lines of stderr.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::outputs::Output;
use crate::stage::{InputFiles, Stage, StageCtx};

/// The stage name every command step has (it enters keys and the lock as `stage`).
pub const STAGE: &str = "cmd";

/// Variables a command always gets (the program must be found).
const ALWAYS_ENV: &[&str] = &["PATH"];

/// How many lines of stderr a failure message shows.
const STDERR_TAIL: usize = 20;

/// What `pipeline.ron` declares for a command step (besides `inputs` and `params`).
#[derive(Debug, Clone, Default)]
pub struct CommandDecl {
    pub cmd: Vec<String>,
    pub outputs: Vec<String>,
    pub code: Vec<String>,
    pub env: Vec<String>,
}

/// One piece of an argument template.
#[derive(Debug, Clone, PartialEq)]
enum Piece {
    Text(String),
    /// `{in.SLOT}`: the folder holding that input's files.
    Input(String),
    /// `{out}`: the folder the outputs are written into.
    Out,
    /// `{params.NAME}`: the param's value (strings bare, anything else as JSON).
    Param(String),
}

/// Splits `arg` into pieces; `{{` and `}}` are literal braces.
fn parse_arg(arg: &str) -> Result<Vec<Piece>> {
    let mut pieces = Vec::new();
    let mut text = String::new();
    let mut chars = arg.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '{' if chars.peek() == Some(&'{') => {
                chars.next();
                text.push('{');
            }
            '}' if chars.peek() == Some(&'}') => {
                chars.next();
                text.push('}');
            }
            '{' => {
                let mut name = String::new();
                loop {
                    match chars.next() {
                        Some('}') => break,
                        Some(c) => name.push(c),
                        None => bail!("unclosed `{{` in `{arg}` (`{{{{` for a brace)"),
                    }
                }
                if !text.is_empty() {
                    pieces.push(Piece::Text(std::mem::take(&mut text)));
                }
                pieces.push(match name.split_once('.') {
                    _ if name == "out" => Piece::Out,
                    Some(("in", slot)) => Piece::Input(slot.to_string()),
                    Some(("params", p)) => Piece::Param(p.to_string()),
                    _ => bail!(
                        "`{{{name}}}` in `{arg}` is not a placeholder (valid: {{out}}, {{in.SLOT}}, {{params.NAME}}; `{{{{` for a brace)"
                    ),
                });
            }
            '}' => bail!("unmatched `}}` in `{arg}` (`}}}}` for a brace)"),
            c => text.push(c),
        }
    }
    if !text.is_empty() {
        pieces.push(Piece::Text(text));
    }
    Ok(pieces)
}

/// The canonical params of a command node: everything that decides its outputs.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CommandParams {
    cmd: Vec<String>,
    outputs: Vec<String>,
    env: Vec<String>,
    /// Code file (relative to the pipeline) -> blake3 of its bytes.
    code: BTreeMap<String, String>,
    params: serde_json::Map<String, Value>,
}

/// A command step as a [`Stage`]: built by the plan from the step's declaration.
pub struct CommandStage {
    step: String,
    decl: CommandDecl,
    inputs: Vec<String>,
    /// The step's declared params: the names `{params.NAME}` and variants may use.
    declared: serde_json::Map<String, Value>,
    /// The pipeline's directory: the working directory and the root of code paths.
    dir: PathBuf,
}

impl CommandStage {
    /// Checks the declaration (placeholders name declared inputs and params; outputs are safe
    /// relative paths; code files exist) and builds the stage.
    pub fn new(
        step: &str,
        decl: &CommandDecl,
        inputs: Vec<String>,
        params: Option<&Value>,
        dir: &Path,
    ) -> Result<CommandStage> {
        let declared = match params {
            None => Default::default(),
            Some(Value::Object(m)) => m.clone(),
            Some(_) => bail!("`params` of a command step must be a map"),
        };
        if decl.cmd.is_empty() {
            bail!("`cmd` is empty: give the program and its arguments");
        }
        if decl.outputs.is_empty() {
            bail!("a command step must declare its `outputs` (files written under {{out}})");
        }
        let mut seen = BTreeSet::new();
        for o in &decl.outputs {
            if !safe_relative(o) {
                bail!(
                    "output `{o}` must be a relative path inside {{out}} (no `..`, no leading `/`)"
                );
            }
            if !seen.insert(o) {
                bail!("output `{o}` is declared twice");
            }
        }
        for arg in &decl.cmd {
            for piece in parse_arg(arg)? {
                match piece {
                    Piece::Input(s) if !inputs.contains(&s) => bail!(
                        "`{{in.{s}}}` in `{arg}`: the step has no input `{s}` (inputs: {})",
                        inputs.join(", ")
                    ),
                    Piece::Param(p) if !declared.contains_key(&p) => bail!(
                        "`{{params.{p}}}` in `{arg}`: the step declares no param `{p}` (params: {})",
                        declared.keys().cloned().collect::<Vec<_>>().join(", ")
                    ),
                    _ => {}
                }
            }
        }
        for c in &decl.code {
            if !safe_relative(c) || !dir.join(c).is_file() {
                // The pipeline's folder is "" when it sits in the working directory.
                let folder = if dir.as_os_str().is_empty() {
                    Path::new(".")
                } else {
                    dir
                };
                bail!(
                    "code file `{c}` is not a file under {} (code paths are relative to the pipeline's folder)",
                    folder.display()
                );
            }
        }
        Ok(CommandStage {
            step: step.to_string(),
            decl: decl.clone(),
            inputs,
            declared,
            // `pipeline.ron` in the working directory has an empty parent.
            dir: if dir.as_os_str().is_empty() {
                PathBuf::from(".")
            } else {
                dir.to_path_buf()
            },
        })
    }

    /// Declared code files, and literal arguments that name a file of the project.
    fn code_files(&self) -> BTreeSet<String> {
        let literal = self.decl.cmd.iter().filter(|a| {
            !a.contains('{') && safe_relative(a) && self.dir.join(a.as_str()).is_file()
        });
        self.decl.code.iter().chain(literal).cloned().collect()
    }

    fn hash_code(&self) -> Result<BTreeMap<String, String>> {
        self.code_files()
            .into_iter()
            .map(|c| {
                let bytes = fs::read(self.dir.join(&c))
                    .with_context(|| format!("step `{}`: reading code file `{c}`", self.step))?;
                Ok((c, blake3::hash(&bytes).to_hex().to_string()))
            })
            .collect()
    }

    fn expand(
        &self,
        arg: &str,
        inputs: &BTreeMap<String, PathBuf>,
        out: &Path,
        params: &serde_json::Map<String, Value>,
    ) -> Result<String> {
        let mut s = String::new();
        for piece in parse_arg(arg)? {
            match piece {
                Piece::Text(t) => s += &t,
                Piece::Out => s += &out.display().to_string(),
                Piece::Input(slot) => s += &inputs[&slot].display().to_string(),
                Piece::Param(p) => match &params[&p] {
                    Value::String(v) => s += v,
                    v => s += &v.to_string(),
                },
            }
        }
        Ok(s)
    }
}

fn safe_relative(p: &str) -> bool {
    !p.is_empty() && !p.starts_with('/') && !p.split('/').any(|c| c == ".." || c.is_empty())
}

/// Copies an input node's files into `dir` under their names, read-only.
fn stage_input(input: &InputFiles, dir: &Path) -> Result<()> {
    fs::create_dir_all(dir)?;
    for (rel, blob) in &input.files {
        let dest = dir.join(rel);
        fs::create_dir_all(dest.parent().expect("under dir"))?;
        fs::copy(blob, &dest).with_context(|| format!("copying input `{rel}`"))?;
        crate::store::set_readonly(&dest)?;
    }
    Ok(())
}

impl Stage for CommandStage {
    fn name(&self) -> &'static str {
        STAGE
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> &'static [&'static str] {
        // The step declares its own inputs; the plan checks placeholders against them.
        &[]
    }
    fn outputs(&self) -> Vec<Output> {
        let files = self.decl.outputs.iter();
        files.map(|o| Output::File(o.clone().into())).collect()
    }
    fn params_type(&self) -> &'static str {
        // The step's own `params` map, declared in the pipeline.
        "command"
    }
    fn normalize_params(&self, overrides: &Value) -> Result<Value> {
        let Value::Object(given) = overrides else {
            bail!("params of a command step must be a map");
        };
        for k in given.keys() {
            if !self.declared.contains_key(k) {
                bail!(
                    "command step `{}` declares no param `{k}` (params: {})",
                    self.step,
                    self.declared.keys().cloned().collect::<Vec<_>>().join(", ")
                );
            }
        }
        let mut env: Vec<String> = ALWAYS_ENV.iter().map(|s| s.to_string()).collect();
        env.extend(self.decl.env.iter().cloned());
        env.sort();
        env.dedup();
        let p = CommandParams {
            cmd: self.decl.cmd.clone(),
            outputs: self.decl.outputs.clone(),
            env,
            code: self.hash_code()?,
            params: given.clone(),
        };
        Ok(serde_json::to_value(p)?)
    }
    fn run(&self, ctx: &mut StageCtx) -> Result<()> {
        let p: CommandParams =
            serde_json::from_value(ctx.params.clone()).context("params of a command step")?;
        if self.hash_code()? != p.code {
            bail!(
                "a code file of step `{}` changed after the plan was built: run again",
                self.step
            );
        }
        let scratch = ctx.scratch_dir()?;
        let mut in_dirs = BTreeMap::new();
        for slot in &self.inputs {
            let dir = scratch.join("in").join(slot);
            stage_input(ctx.input(slot)?, &dir)?;
            in_dirs.insert(slot.clone(), dir);
        }
        let out = ctx.out_dir().to_path_buf();
        fs::create_dir_all(&out)?;
        let argv = p
            .cmd
            .iter()
            .map(|a| self.expand(a, &in_dirs, &out, &p.params))
            .collect::<Result<Vec<_>>>()?;
        tracing::info!("command: {}", argv.join(" "));
        let (stdout_path, stderr_path) = (scratch.join("stdout"), scratch.join("stderr"));
        // Its own process group, so that a stop kills every process the command started, not
        // just the one the runner spawned.
        let mut child = Command::new(&argv[0])
            .process_group(0)
            .args(&argv[1..])
            .current_dir(&self.dir)
            .env_clear()
            .envs(
                p.env
                    .iter()
                    .filter_map(|k| std::env::var_os(k).map(|v| (k, v))),
            )
            .stdin(Stdio::null())
            .stdout(fs::File::create(&stdout_path)?)
            .stderr(fs::File::create(&stderr_path)?)
            .spawn()
            .with_context(|| format!("cannot start `{}`", argv[0]))?;
        let status = loop {
            if let Some(s) = child.try_wait()? {
                // A background process it left behind belongs to the step too.
                kill_group(&child);
                break s;
            }
            if let Err(e) = ctx.check_cancelled() {
                kill_group(&child);
                let _ = child.wait();
                return Err(e);
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let stdout = fs::read_to_string(&stdout_path).unwrap_or_default();
        let stderr = fs::read_to_string(&stderr_path).unwrap_or_default();
        for line in stdout.lines() {
            tracing::info!("stdout: {line}");
        }
        for line in stderr.lines() {
            tracing::warn!("stderr: {line}");
        }
        if !status.success() {
            let lines: Vec<&str> = stderr.lines().collect();
            let tail = lines[lines.len().saturating_sub(STDERR_TAIL)..].join("\n");
            bail!("`{}` failed ({status}); stderr ends:\n{tail}", argv[0]);
        }
        // The runner checks that exactly the declared outputs were written.
        Ok(())
    }
}

/// Kills the process group `child` leads (the command and everything it started).
fn kill_group(child: &std::process::Child) {
    // SAFETY: kill(2) on the group this runner created for the child; ESRCH (gone) is fine.
    unsafe { libc::kill(-(child.id() as i32), libc::SIGKILL) };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arguments_split_into_text_and_placeholders_with_escaped_braces() {
        assert_eq!(
            parse_arg("--k={params.k}/{in.x}{out}{{}}").unwrap(),
            [
                Piece::Text("--k=".into()),
                Piece::Param("k".into()),
                Piece::Text("/".into()),
                Piece::Input("x".into()),
                Piece::Out,
                Piece::Text("{}".into()),
            ]
        );
        assert!(parse_arg("{inputs.x}")
            .unwrap_err()
            .to_string()
            .contains("valid:"));
        assert!(parse_arg("a}b").is_err());
        assert!(parse_arg("{out")
            .unwrap_err()
            .to_string()
            .contains("unclosed"));
    }
}
