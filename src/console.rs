//! Writing to stdout where the reader may go away: `quadbatch run ... | head -2` closes the
//! pipe after two lines, and `println!` would then panic. A failed write ends the output
//! instead; the command goes on to finish its files, as if the reader had read everything.

use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set once a write to stdout failed (a closed pipe): later output is dropped.
static STDOUT_GONE: AtomicBool = AtomicBool::new(false);

/// Writes `args` to stdout and flushes; a failed write ends the output, never the program.
pub fn say(args: std::fmt::Arguments<'_>) {
    if STDOUT_GONE.load(Ordering::Relaxed) {
        return;
    }
    let mut o = std::io::stdout().lock();
    if o.write_fmt(args).and_then(|()| o.flush()).is_err() {
        STDOUT_GONE.store(true, Ordering::Relaxed);
    }
}

/// `println!` that survives a closed stdout ([`say`]).
macro_rules! outln {
    () => { $crate::console::say(format_args!("\n")) };
    ($($t:tt)*) => { $crate::console::say(format_args!("{}\n", format_args!($($t)*))) };
}
pub(crate) use outln;
