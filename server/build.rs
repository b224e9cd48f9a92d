//! Rebuilds the server when the dashboard (web/) changes. Its built-in copy
//! (`http::serve::Dashboard`) embeds each file with `include_bytes!`, which tracks the files that
//! were there at the last build but not files added to web/ since.
fn main() {
    println!("cargo::rerun-if-changed=../web");
}
