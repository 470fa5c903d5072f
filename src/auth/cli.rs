//! `cardiofuse tokens create|list|revoke` and `cardiofuse audit verify`:
//! they open the same database `serve` uses (`--data-dir`/`--database`, or
//! the same environment variables), so they work beside a running server.

use super::{audit, tokens, Role};
use crate::store::clock::now_ms;
use crate::store::Store;
use anyhow::Context;
use clap::{Args, Subcommand};
use std::path::PathBuf;
use uuid::Uuid;

/// Where the database is, as `serve` takes it.
#[derive(Debug, Clone, Args)]
pub struct StoreArgs {
    /// Directory holding the database, studies and job artifacts.
    #[arg(long, env = "CARDIOFUSE_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,
    /// SQLite database file; defaults to `<data-dir>/cardiofuse.db`.
    #[arg(long, env = "CARDIOFUSE_DATABASE")]
    pub database: Option<PathBuf>,
}

impl StoreArgs {
    async fn open(&self) -> anyhow::Result<Store> {
        let db = self
            .database
            .clone()
            .unwrap_or_else(|| self.data_dir.join("cardiofuse.db"));
        Store::open(&self.data_dir, &db)
            .await
            .with_context(|| format!("opening {}", db.display()))
    }
}

/// `cardiofuse tokens …`.
#[derive(Debug, Subcommand)]
pub enum TokensCommand {
    /// Make a token; prints the token alone on stdout, once (it is stored only as a hash).
    Create {
        /// Database.
        #[command(flatten)]
        store: StoreArgs,
        /// The tenant whose resources the token sees.
        #[arg(long)]
        tenant: String,
        /// What it may do.
        #[arg(long, value_enum)]
        role: Role,
        /// A note saying who holds it (e.g. `pacs-router`).
        #[arg(long)]
        label: Option<String>,
    },
    /// List tokens (id, tenant, role, label, created, revoked), one per line as JSON.
    List {
        /// Database.
        #[command(flatten)]
        store: StoreArgs,
    },
    /// Revoke a token by id; requests with it are refused from then on.
    Revoke {
        /// Database.
        #[command(flatten)]
        store: StoreArgs,
        /// The token's id (from `tokens list` or `create`'s stderr).
        id: Uuid,
    },
}

/// `cardiofuse audit …`.
#[derive(Debug, Subcommand)]
pub enum AuditCommand {
    /// Walk the hash chain; exits non-zero naming each edited, deleted or cut row.
    Verify {
        /// Database.
        #[command(flatten)]
        store: StoreArgs,
    },
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

/// Who ran the command, for the audit trail.
fn cli_actor() -> String {
    let user = std::env::var("USER")
        .or_else(|_| std::env::var("LOGNAME"))
        .unwrap_or_else(|_| "unknown".into());
    format!("cli:{}", user.chars().take(64).collect::<String>())
}

/// Runs `tokens …`.
///
/// # Errors
/// When the database cannot be opened or the change is refused.
pub fn run_tokens(cmd: TokensCommand) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        match cmd {
            TokensCommand::Create {
                store,
                tenant,
                role,
                label,
            } => {
                let store = store.open().await?;
                let (rec, token) = tokens::create(
                    &store,
                    &cli_actor(),
                    &tenant,
                    role,
                    label.as_deref(),
                    now_ms(),
                )
                .await?;
                // the secret alone on stdout (scripts capture it); the rest on stderr
                println!("{token}");
                eprintln!(
                    "created token {} (tenant {}, role {}); it is shown only now",
                    rec.id,
                    rec.tenant,
                    rec.role.as_str()
                );
                store.close().await;
            }
            TokensCommand::List { store } => {
                let store = store.open().await?;
                for t in tokens::list(&store).await? {
                    println!("{}", serde_json::to_string(&t)?);
                }
                store.close().await;
            }
            TokensCommand::Revoke { store, id } => {
                let store = store.open().await?;
                let done = tokens::revoke(&store, &cli_actor(), id, now_ms()).await?;
                store.close().await;
                anyhow::ensure!(done, "no unrevoked token has id {id}");
                eprintln!("revoked token {id}");
            }
        }
        Ok(())
    })
}

/// Runs `audit …`.
///
/// # Errors
/// When the database cannot be opened or the chain is broken.
pub fn run_audit(cmd: AuditCommand) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        match cmd {
            AuditCommand::Verify { store } => {
                let store = store.open().await?;
                let report = audit::verify(&store).await?;
                store.close().await;
                for (seq, why) in &report.problems {
                    println!("row {seq}: {why}");
                }
                println!("rows {} head {}", report.rows, report.head);
                anyhow::ensure!(
                    report.is_intact(),
                    "the audit trail is broken: {} problem(s)",
                    report.problems.len()
                );
            }
        }
        Ok(())
    })
}
