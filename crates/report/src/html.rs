//! The HTML page every quadstate report shares (`assess`, the estimate report): one style,
//! escaped text.

/// `text` with the HTML metacharacters escaped.
pub fn esc(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The page's head and title heading; close it with [`page_end`].
pub fn page_start(title: &str) -> String {
    format!(
        "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>{0}</title>\n<style>body{{font-family:sans-serif;max-width:1250px;margin:auto}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:4px 8px;text-align:left}}img{{max-width:100%}}</style></head><body>\n<h1>{0}</h1>\n",
        esc(title)
    )
}

/// A summary table's row.
pub fn row(key: &str, value: &str) -> String {
    format!("<tr><th>{}</th><td>{}</td></tr>\n", esc(key), esc(value))
}

/// A plot with its caption.
pub fn figure(file: &str, caption: &str) -> String {
    format!(
        "<figure><img src=\"{}\" alt=\"{1}\"><figcaption>{1}</figcaption></figure>\n",
        esc(file),
        esc(caption)
    )
}

pub fn page_end() -> &'static str {
    "</body></html>\n"
}
