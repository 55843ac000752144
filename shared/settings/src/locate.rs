//! Where a dotted key is written in a TOML text, so a failed check names its line.

/// 1-based line of `key` (`pipeline.camera.replay`, `nodes[2].path`) in `text`: the line of its
/// value, or of the deepest table on the path that is written; `None` when none of it is written
/// (a default) or the text does not parse.
pub fn line_of(text: &str, key: &str) -> Option<usize> {
    let doc = toml_edit::ImDocument::parse(text).ok()?;
    let mut item = doc.as_item();
    let mut best = None;
    for part in key.split('.') {
        let (name, index) = match part.split_once('[') {
            Some((n, rest)) => (n, rest.trim_end_matches(']').parse::<usize>().ok()),
            None => (part, None),
        };
        let Some(next) = item.get(name) else { break };
        item = next;
        if let Some(i) = index {
            let Some(next) = item.get(i) else { break };
            item = next;
        }
        if let Some(span) = item.span() {
            best = Some(span.start);
        }
    }
    best.map(|offset| crate::line_of_offset(text, offset))
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXT: &str = "[pipeline]\nnamespace = \"a\"\ntau = 0\n\n[pipeline.camera]\nsource = \"replay\"\n\n[[nodes]]\nid = \"a\"\n\n[[nodes]]\nid = \"b\"\npath = \"x\"\n";

    #[test]
    fn values_tables_and_array_entries_are_found() {
        assert_eq!(line_of(TEXT, "pipeline.tau"), Some(3));
        assert_eq!(line_of(TEXT, "pipeline.camera.source"), Some(6));
        // Not written: the line of the deepest written table on the way.
        assert_eq!(line_of(TEXT, "pipeline.camera.replay"), Some(5));
        assert_eq!(line_of(TEXT, "nodes[1].path"), Some(13));
        assert_eq!(line_of(TEXT, "nodes[0].id"), Some(9));
        assert_eq!(line_of("", "pipeline.tau"), None);
    }
}
