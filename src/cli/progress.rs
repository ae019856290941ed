//! Progress bars for long work: shown only when stderr is a terminal (and not with -q).

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A bar of `len` units (0 when unknown), hidden unless stderr is a terminal.
pub(crate) fn bar(len: u64, unit: &str) -> ProgressBar {
    let bar = if super::stderr_is_tty() && !super::quiet() {
        ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr())
    } else {
        ProgressBar::hidden()
    };
    let template =
        format!("{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{msg}} (eta {{eta}})");
    if let Ok(style) = ProgressStyle::with_template(&template) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}
