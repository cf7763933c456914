//! The report as a document: headings, paragraphs, tables and images, written out as Markdown
//! and as a self-contained HTML page.

use std::fmt::Write as _;

/// One block of the document.
pub(super) enum Block {
    Heading(usize, String),
    Para(String),
    Table(Vec<String>, Vec<Vec<String>>),
    Image(String, String),
}

#[derive(Default)]
pub(super) struct Doc {
    blocks: Vec<Block>,
}

impl Doc {
    pub(super) fn h(&mut self, level: usize, text: impl Into<String>) {
        self.blocks.push(Block::Heading(level, text.into()));
    }
    pub(super) fn p(&mut self, text: impl Into<String>) {
        self.blocks.push(Block::Para(text.into()));
    }
    pub(super) fn table(&mut self, head: Vec<String>, rows: Vec<Vec<String>>) {
        self.blocks.push(Block::Table(head, rows));
    }
    pub(super) fn img(&mut self, path: &str, alt: &str) {
        self.blocks.push(Block::Image(path.into(), alt.into()));
    }

    pub(super) fn markdown(&self) -> String {
        let mut s = String::new();
        for b in &self.blocks {
            match b {
                Block::Heading(l, t) => {
                    let _ = writeln!(s, "{} {t}\n", "#".repeat(*l));
                }
                Block::Para(t) => {
                    let _ = writeln!(s, "{t}\n");
                }
                Block::Table(head, rows) => {
                    let _ = writeln!(s, "| {} |", head.join(" | "));
                    let _ = writeln!(
                        s,
                        "|{}|",
                        head.iter().map(|_| "---").collect::<Vec<_>>().join("|")
                    );
                    for r in rows {
                        let _ = writeln!(s, "| {} |", r.join(" | "));
                    }
                    s.push('\n');
                }
                Block::Image(p, alt) => {
                    let _ = writeln!(s, "![{alt}]({p})\n");
                }
            }
        }
        s
    }

    pub(super) fn html(&self, title: &str) -> String {
        let mut s = format!(
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title>\n<style>\
             body{{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.45;color:#222}}\
             table{{border-collapse:collapse;margin:1em 0;font-size:0.9em}}\
             th,td{{border:1px solid #ccc;padding:3px 8px;text-align:right}}\
             th{{background:#f3f3f3}} td:first-child,th:first-child{{text-align:left}}\
             img{{max-width:100%}} code{{background:#f5f5f5;padding:1px 3px}}\
             </style></head><body>\n",
            esc(title)
        );
        for b in &self.blocks {
            match b {
                Block::Heading(l, t) => {
                    let _ = writeln!(s, "<h{l}>{}</h{l}>", inline(t));
                }
                Block::Para(t) => {
                    let _ = writeln!(s, "<p>{}</p>", inline(t));
                }
                Block::Table(head, rows) => {
                    s.push_str("<table><thead><tr>");
                    for h in head {
                        let _ = write!(s, "<th>{}</th>", inline(h));
                    }
                    s.push_str("</tr></thead><tbody>\n");
                    for r in rows {
                        s.push_str("<tr>");
                        for c in r {
                            let _ = write!(s, "<td>{}</td>", inline(c));
                        }
                        s.push_str("</tr>\n");
                    }
                    s.push_str("</tbody></table>\n");
                }
                Block::Image(p, alt) => {
                    let _ = writeln!(s, "<p><img src=\"{}\" alt=\"{}\"></p>", esc(p), esc(alt));
                }
            }
        }
        s.push_str("</body></html>\n");
        s
    }
}

pub(super) fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// Escapes and turns Markdown's `**bold**` and `` `code` `` into HTML.
pub(super) fn inline(s: &str) -> String {
    let e = esc(s);
    let mut out = String::new();
    for (i, part) in e.split("**").enumerate() {
        if i % 2 == 1 {
            let _ = write!(out, "<b>{part}</b>");
        } else {
            out.push_str(part);
        }
    }
    let mut o2 = String::new();
    for (i, part) in out.split('`').enumerate() {
        if i % 2 == 1 {
            let _ = write!(o2, "<code>{part}</code>");
        } else {
            o2.push_str(part);
        }
    }
    o2
}
