//! MAVLink 2 STATUSTEXT chunks put back together: a text longer than 50 bytes travels as
//! several messages that share an `id` (non-zero) and count up in `chunk_seq`; the chunk with
//! fewer than 50 bytes (or an empty one) ends it. A text with `id` 0 is a single chunk.

use mavlink::dialects::common::{MavSeverity, STATUSTEXT_DATA};

const CHUNK: usize = 50;

/// A text being put together.
#[derive(Clone, Debug)]
struct Partial {
    from: (u8, u8),
    id: u16,
    next_seq: u8,
    severity: MavSeverity,
    text: String,
}

/// Joins STATUSTEXT chunks per sender.
#[derive(Clone, Debug, Default)]
pub struct StatusTextAssembler {
    partial: Vec<Partial>,
}

fn chunk_text(st: &STATUSTEXT_DATA) -> (String, bool) {
    let end = st
        .text
        .iter()
        .position(|&b| b == 0)
        .unwrap_or(st.text.len());
    (
        String::from_utf8_lossy(&st.text[..end]).into_owned(),
        end < CHUNK,
    )
}

impl StatusTextAssembler {
    /// A chunk from `from` (system, component). Returns every text it completes: the text this
    /// chunk ends, and an unfinished one from the same sender that a new text cut off (with
    /// " [...]" where its end was lost).
    pub fn push(&mut self, from: (u8, u8), st: &STATUSTEXT_DATA) -> Vec<(MavSeverity, String)> {
        let (text, last) = chunk_text(st);
        let mut out = Vec::new();
        let i = self.partial.iter().position(|p| p.from == from);
        // A chunk of another text, or out of order: the text in progress is cut off.
        if let Some(k) = i
            && (st.id == 0
                || self.partial[k].id != st.id
                || self.partial[k].next_seq != st.chunk_seq)
        {
            let p = self.partial.remove(k);
            out.push((p.severity, format!("{} [...]", p.text)));
        }
        if st.id == 0 {
            out.push((st.severity, text));
            return out;
        }
        match self.partial.iter_mut().find(|p| p.from == from) {
            Some(p) => {
                p.text.push_str(&text);
                p.next_seq = p.next_seq.wrapping_add(1);
                if last {
                    let k = self
                        .partial
                        .iter()
                        .position(|p| p.from == from)
                        .unwrap_or(0);
                    let p = self.partial.remove(k);
                    out.push((p.severity, p.text));
                }
            }
            None if st.chunk_seq == 0 && last => out.push((st.severity, text)),
            None if st.chunk_seq == 0 => self.partial.push(Partial {
                from,
                id: st.id,
                next_seq: 1,
                severity: st.severity,
                text,
            }),
            // The middle of a text whose start was lost.
            None => out.push((st.severity, format!("[...] {text}"))),
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(id: u16, seq: u8, text: &str) -> STATUSTEXT_DATA {
        STATUSTEXT_DATA {
            severity: MavSeverity::MAV_SEVERITY_INFO,
            text: text.into(),
            id,
            chunk_seq: seq,
        }
    }

    #[test]
    fn chunks_are_joined_per_sender() {
        let mut a = StatusTextAssembler::default();
        let long: String = "x".repeat(50);
        assert!(a.push((1, 191), &chunk(7, 0, &long)).is_empty());
        // Another sender in between does not disturb it.
        assert_eq!(
            a.push((1, 1), &chunk(0, 0, "Takeoff detected")),
            vec![(MavSeverity::MAV_SEVERITY_INFO, "Takeoff detected".into())]
        );
        let done = a.push((1, 191), &chunk(7, 1, "end"));
        assert_eq!(
            done,
            vec![(MavSeverity::MAV_SEVERITY_INFO, format!("{long}end"))]
        );
        // A text of exactly 50 bytes is closed by an empty chunk.
        assert!(a.push((1, 191), &chunk(8, 0, &long)).is_empty());
        assert_eq!(a.push((1, 191), &chunk(8, 1, "")).len(), 1);
        // A new text cuts off one whose end was lost.
        assert!(a.push((1, 191), &chunk(9, 0, &long)).is_empty());
        let out = a.push((1, 191), &chunk(10, 0, "short"));
        assert_eq!(out.len(), 2);
        assert!(out[0].1.ends_with("[...]"));
        assert_eq!(out[1].1, "short");
    }
}
