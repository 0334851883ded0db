//! `temu schema`: TEMU's JSON Schemas — list them, print one, or validate
//! JSON documents (captured alerts, predictions, service summaries) against
//! one (`temu_schemas::json_schemas`).

use std::path::PathBuf;

use anyhow::{anyhow, bail, Context, Result};
use temu_schemas::json_schemas::{schema, violations, SCHEMAS};

#[derive(Debug, clap::Subcommand)]
pub enum SchemaCommand {
    /// The schemas' names.
    List,
    /// Print one schema.
    Print {
        /// Its name (`temu schema list`), e.g. slip_alert or summary/window.
        name: String,
    },
    /// Check JSON files against a schema: one line per violation; exits 1 if any file breaks it.
    /// A file of several JSON values one per line (`temu alerts --json > f`) is checked value by value.
    Validate {
        /// The schema's name, e.g. slip_alert or summary/infer.
        name: String,
        /// JSON files.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
}

/// Documents that broke their schema (exit status 1, the lines already printed).
#[derive(Debug)]
pub struct Invalid(pub usize);

impl std::fmt::Display for Invalid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} document(s) do not follow the schema", self.0)
    }
}

impl std::error::Error for Invalid {}

pub fn run(cmd: SchemaCommand) -> Result<()> {
    match cmd {
        SchemaCommand::List => {
            for (name, _) in SCHEMAS {
                println!("{name}");
            }
            Ok(())
        }
        SchemaCommand::Print { name } => {
            println!("{}", schema(&name).ok_or_else(|| unknown(&name))?.trim_end());
            Ok(())
        }
        SchemaCommand::Validate { name, files } => {
            let s = schema(&name).ok_or_else(|| unknown(&name))?;
            let mut bad = 0;
            for f in &files {
                let text = std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
                let docs: Vec<(String, serde_json::Value)> = match serde_json::from_str(&text) {
                    Ok(v) => vec![(f.display().to_string(), v)],
                    // JSON lines: one document per non-empty line.
                    Err(_) => text
                        .lines()
                        .enumerate()
                        .filter(|(_, l)| !l.trim().is_empty())
                        .map(|(i, l)| {
                            serde_json::from_str(l).map(|v| (format!("{}:{}", f.display(), i + 1), v)).with_context(|| format!("{}:{}: not JSON", f.display(), i + 1))
                        })
                        .collect::<Result<_>>()?,
                };
                for (at, v) in docs {
                    let errs = violations(s, &v).map_err(|e| anyhow!("{name}: {e}"))?;
                    if errs.is_empty() {
                        println!("{at}: ok");
                    } else {
                        bad += 1;
                        for e in errs {
                            println!("{at}: {e}");
                        }
                    }
                }
            }
            if bad > 0 {
                bail!(Invalid(bad));
            }
            Ok(())
        }
    }
}

fn unknown(name: &str) -> anyhow::Error {
    anyhow!("no schema `{name}`; `temu schema list` names them: {}", SCHEMAS.map(|(n, _)| n).join(", "))
}
