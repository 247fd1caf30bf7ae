//! The `clustergnn` command line: one small file per command; the work is done by the library.

mod bench;
mod collection;
mod common;
mod convert;
mod dev;
mod eval;
mod localize;
mod pair;
mod prepare;
mod train;
mod vocabulary;

use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "clustergnn",
    version,
    about = "Learned sparse feature matching (ClusterGNN, LightGlue)"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    Match(pair::MatchArgs),
    MatchPairs(collection::MatchPairsArgs),
    ExportColmap(collection::ExportColmapArgs),
    Localize(localize::LocalizeArgs),
    Extract(pair::ExtractArgs),
    Eval(eval::EvalArgs),
    Score(eval::ScoreArgs),
    Prepare(prepare::PrepareArgs),
    Train(train::TrainArgs),
    Distill(train::DistillArgs),
    Convert(convert::ConvertArgs),
    Bench(bench::BenchArgs),
    Vocabulary(vocabulary::VocabularyArgs),
    /// Developers' commands: benchmark children of the scripts, center fitting.
    #[command(subcommand, hide = true)]
    Dev(dev::DevCmd),
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Cmd::Match(a) => a.run(),
        Cmd::MatchPairs(a) => a.run(),
        Cmd::ExportColmap(a) => a.run(),
        Cmd::Localize(a) => a.run(),
        Cmd::Extract(a) => a.run(),
        Cmd::Eval(a) => a.run(),
        Cmd::Score(a) => a.run(),
        Cmd::Prepare(a) => a.run(),
        Cmd::Train(a) => a.run(),
        Cmd::Distill(a) => a.run(),
        Cmd::Convert(a) => a.run(),
        Cmd::Bench(a) => a.run(),
        Cmd::Vocabulary(a) => a.run(),
        Cmd::Dev(c) => c.run(),
    }
}

/// Exit codes: 0 success, 1 a user error (bad input, file, configuration), 2 an internal error.
fn exit_code(e: &anyhow::Error) -> u8 {
    match e.downcast_ref::<clustergnn::Error>() {
        Some(clustergnn::Error::Candle(_)) => 2,
        Some(_) => 1,
        None => 1,
    }
}

fn main() -> ExitCode {
    clustergnn::alloc::tune_allocator();
    // SAFETY: the first statements of `main`: no other thread exists yet.
    unsafe { clustergnn::alloc::quiet_idle_workers() };
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .init();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(exit_code(&e))
        }
    }
}
