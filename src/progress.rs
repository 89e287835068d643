//! Progress bars: drawn on a terminal only, hidden when asked to be quiet.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar of `len` steps in `template`'s style, or a hidden one when `shown` is false.
pub fn bar(len: u64, shown: bool, template: &str) -> ProgressBar {
    let bar = if shown {
        ProgressBar::new(len)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(ProgressStyle::with_template(template).expect("valid template"));
    bar
}
