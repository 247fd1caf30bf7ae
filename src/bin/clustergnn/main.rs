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

/// The library names its options as Python does (option `max_keypoints`); the CLI's user reads
/// them as the flags that set them (`--max-keypoints`).
fn as_flags(message: &str) -> String {
    let mut out = String::with_capacity(message.len());
    let mut rest = message;
    while let Some(at) = rest.find("option `") {
        let name_at = at + "option `".len();
        match rest[name_at..].find('`') {
            Some(len)
                if rest[name_at..name_at + len]
                    .bytes()
                    .all(|b| b.is_ascii_lowercase() || b == b'_') =>
            {
                out.push_str(&rest[..at]);
                out.push_str("`--");
                out.push_str(&rest[name_at..name_at + len].replace('_', "-"));
                out.push('`');
                rest = &rest[name_at + len + 1..];
            }
            _ => {
                out.push_str(&rest[..name_at]);
                rest = &rest[name_at..];
            }
        }
    }
    out.push_str(rest);
    out
}

/// Big buffers are reused from one arena instead of being mapped afresh (see `BigBlocks`).
#[global_allocator]
static ALLOCATOR: clustergnn::alloc::BigBlocks = clustergnn::alloc::BigBlocks;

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
            eprintln!("error: {}", as_flags(&format!("{e:#}")));
            ExitCode::from(exit_code(&e))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::as_flags;

    #[test]
    fn library_options_read_as_flags() {
        assert_eq!(
            as_flags("too large; keep fewer keypoints (option `max_keypoints`)"),
            "too large; keep fewer keypoints (`--max-keypoints`)"
        );
        assert_eq!(
            as_flags("option `threshold` 2: out of range; set option `resume`"),
            "`--threshold` 2: out of range; set `--resume`"
        );
        // Anything else in backquotes stays as it is.
        assert_eq!(
            as_flags("matcher `nn`; option `Not A Name`"),
            "matcher `nn`; option `Not A Name`"
        );
        assert_eq!(as_flags("option `unclosed"), "option `unclosed");
    }
}
