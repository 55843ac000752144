//! The start order and the nodes a mode leaves out.

use super::Node;
use r3dp_schemas::Stage;
use r3dp_settings::Mode;
use std::collections::HashMap;

/// In inline mode the fast encoder runs VGGT itself: slow-encoder nodes are left out, and so are
/// the inputs that named them (the camera counts its frame readers from the inputs).
pub(super) fn drop_slow_encoders_if_inline(mode: Mode, nodes: &mut Vec<Node>) {
    if mode != Mode::Inline {
        return;
    }
    let gone: Vec<String> = nodes
        .iter()
        .filter(|n| n.stage == Some(Stage::SlowEncoder))
        .map(|n| format!("{}/", n.id))
        .collect();
    nodes.retain(|n| n.stage != Some(Stage::SlowEncoder));
    for n in nodes.iter_mut() {
        n.inputs.retain(|i| !gone.iter().any(|g| i.starts_with(g)));
    }
}

/// Start order: a node starts after every node that reads its outputs, so no sample is published
/// before its readers are connected. The camera's own inputs (the action chunks) are the control
/// loop's feedback edge and do not count: the camera, which everything reads, starts last.
pub(super) fn start_order(nodes: &[Node]) -> Vec<usize> {
    let id_of: HashMap<&str, usize> = nodes
        .iter()
        .enumerate()
        .map(|(i, n)| (n.id.as_str(), i))
        .collect();
    // readers[p] = nodes that read p's outputs.
    let mut readers: Vec<Vec<usize>> = vec![Vec::new(); nodes.len()];
    for (c, n) in nodes.iter().enumerate() {
        if n.stage == Some(Stage::Camera) {
            continue;
        }
        for input in &n.inputs {
            if let Some(&p) = input.split('/').next().and_then(|s| id_of.get(s))
                && p != c
            {
                readers[p].push(c);
            }
        }
    }
    let mut started = vec![false; nodes.len()];
    let mut order = Vec::new();
    while order.len() < nodes.len() {
        // Ready: all readers started. A cycle left after ignoring feedback: take file order.
        let next = (0..nodes.len())
            .find(|&i| !started[i] && readers[i].iter().all(|&r| started[r]))
            .or_else(|| (0..nodes.len()).find(|&i| !started[i]))
            .expect("an unstarted node remains");
        started[next] = true;
        order.push(next);
    }
    order
}
