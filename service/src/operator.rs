//! Operator control and alerts: the overrides operators set per swarm or for
//! all swarms (defensive posture or hold; they live here, not with the
//! model, so they persist across reloads and episodes), and the alert hub
//! that the safety monitor, the overrides and reloads report to (a
//! broadcast for `WatchAlerts`, a counter per kind, a log line).

use std::collections::HashMap;
use std::sync::RwLock;

use tokio::sync::broadcast;

/// What an operator ordered for a swarm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// The deterministic defensive posture.
    Defensive,
    /// Station keeping.
    Hold,
}

/// Whom an override is for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// One swarm.
    Swarm(String),
    /// Every swarm (a per-swarm override wins).
    All,
}

#[derive(Debug, Default)]
struct Table {
    all: Option<Order>,
    swarms: HashMap<String, Order>,
}

/// The overrides in force.
#[derive(Debug, Default)]
pub struct Overrides {
    table: RwLock<Table>,
}

impl Overrides {
    /// The order in force for `swarm`: its own, else the all-swarms one.
    pub fn get(&self, swarm: &str) -> Option<Order> {
        let t = self.table.read().unwrap_or_else(|e| e.into_inner());
        if t.swarms.is_empty() {
            return t.all;
        }
        t.swarms.get(swarm).copied().or(t.all)
    }

    /// Sets (`Some`) or releases (`None`) an override; returns the number of
    /// per-swarm overrides and the all-swarms one afterwards. Releasing all
    /// clears every override.
    pub fn set(&self, target: &Target, order: Option<Order>) -> (usize, Option<Order>) {
        let mut t = self.table.write().unwrap_or_else(|e| e.into_inner());
        match (target, order) {
            (Target::Swarm(s), Some(o)) => {
                t.swarms.insert(s.clone(), o);
            }
            (Target::Swarm(s), None) => {
                t.swarms.remove(s);
            }
            (Target::All, Some(o)) => t.all = Some(o),
            (Target::All, None) => {
                t.all = None;
                t.swarms.clear();
            }
        }
        metrics::gauge!("picket_overrides", "target" => "swarm").set(t.swarms.len() as f64);
        metrics::gauge!("picket_overrides", "target" => "all").set(if t.all.is_some() {
            1.0
        } else {
            0.0
        });
        (t.swarms.len(), t.all)
    }
}

/// What an alert is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AlertKind {
    /// The safety monitor forced the defensive posture.
    MonitorEngaged,
    /// The safety monitor released the swarm.
    MonitorReleased,
    /// Attacker behaviour far from the checkpoint's statistics.
    Anomaly,
    /// An operator set or released an override.
    Override,
    /// A new version serves.
    VersionChanged,
    /// A checkpoint was refused.
    LoadFailed,
    /// A superseded version's live episodes passed the drain bound and move
    /// to the serving version.
    VersionDrained,
    /// A canary started, was decided or extended.
    Canary,
}

impl AlertKind {
    /// The label used in metrics and logs.
    pub fn label(self) -> &'static str {
        match self {
            Self::MonitorEngaged => "monitor_engaged",
            Self::MonitorReleased => "monitor_released",
            Self::Anomaly => "anomaly",
            Self::Override => "override",
            Self::VersionChanged => "version_changed",
            Self::LoadFailed => "load_failed",
            Self::VersionDrained => "version_drained",
            Self::Canary => "canary",
        }
    }
}

/// One alert.
#[derive(Debug, Clone, PartialEq)]
pub struct Alert {
    /// What it is about.
    pub kind: AlertKind,
    /// The swarm, if it concerns one.
    pub swarm_id: String,
    /// The serving model version.
    pub model_version: String,
    /// The damage rate estimate (monitor alerts), points/s.
    pub damage_rate: f64,
    /// For people.
    pub message: String,
    /// ms since the Unix epoch.
    pub unix_ms: u64,
}

/// The alert hub.
#[derive(Debug)]
pub struct Alerts {
    tx: broadcast::Sender<Alert>,
}

impl Alerts {
    /// A hub buffering `capacity` alerts per watcher.
    pub fn new(capacity: usize) -> Self {
        Self {
            tx: broadcast::channel(capacity.max(1)).0,
        }
    }

    /// Raises an alert: log, metric, stream.
    pub fn raise(&self, alert: Alert) {
        metrics::counter!("picket_alerts_total", "kind" => alert.kind.label()).increment(1);
        match alert.kind {
            AlertKind::MonitorEngaged
            | AlertKind::Anomaly
            | AlertKind::LoadFailed
            | AlertKind::VersionDrained => {
                tracing::warn!(kind = alert.kind.label(), swarm = %alert.swarm_id, version = %alert.model_version, rate = alert.damage_rate, "{}", alert.message)
            }
            _ => {
                tracing::info!(kind = alert.kind.label(), swarm = %alert.swarm_id, version = %alert.model_version, rate = alert.damage_rate, "{}", alert.message)
            }
        }
        // No watcher is not an error.
        let _ = self.tx.send(alert);
    }

    /// A new watcher: sees alerts raised from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<Alert> {
        self.tx.subscribe()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_swarm_override_wins_over_the_all_swarms_one_and_release_all_clears_both() {
        let o = Overrides::default();
        assert_eq!(o.get("a"), None);
        o.set(&Target::All, Some(Order::Defensive));
        o.set(&Target::Swarm("a".into()), Some(Order::Hold));
        assert_eq!(o.get("a"), Some(Order::Hold));
        assert_eq!(o.get("b"), Some(Order::Defensive));
        o.set(&Target::Swarm("a".into()), None);
        assert_eq!(o.get("a"), Some(Order::Defensive));
        o.set(&Target::Swarm("a".into()), Some(Order::Hold));
        assert_eq!(o.set(&Target::All, None), (0, None));
        assert_eq!(o.get("a"), None);
    }
}
