//! Terminal progress bars (indicatif) behind the runner's [`RunProgress`] seam: one bar for the
//! run and one per running node, drawn on stderr. Part of the `cli` feature.

use std::sync::Arc;

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::stage::{ProgressSink, RunProgress};

pub struct Bars(MultiProgress);

impl Bars {
    pub fn stderr() -> Bars {
        Bars(MultiProgress::with_draw_target(ProgressDrawTarget::stderr()))
    }
    fn bar(&self, template: &str, len: u64) -> ProgressBar {
        let b = self.0.add(ProgressBar::new(len));
        b.set_style(
            ProgressStyle::with_template(template)
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        b
    }
}

impl RunProgress for Bars {
    fn overall(&self, what: &str, total: u64) -> Arc<dyn ProgressSink> {
        let template = format!("{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {what} {{msg}}");
        Arc::new(Bar(self.bar(&template, total)))
    }
    fn node(&self, name: &str) -> Arc<dyn ProgressSink> {
        let b = self.bar("  {prefix:40!} [{bar:20}] {pos}/{len} {msg}", 0);
        b.set_prefix(name.to_string());
        Arc::new(Bar(b))
    }
}

struct Bar(ProgressBar);

impl ProgressSink for Bar {
    fn set(&self, done: u64, total: u64, message: &str) {
        self.0.set_length(total);
        self.0.set_position(done);
        self.0.set_message(message.to_string());
    }
    fn finish(&self) {
        self.0.finish_and_clear();
    }
}
