//! The `nlbac` command line: `replay`, `train`, `eval`, `act`, `check-update`, `check-loop`
//! (see [`nlbac::cli::main`]; every subcommand is a thin wrapper over a
//! library function in `nlbac::cli`).

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    nlbac::cli::main()
}
