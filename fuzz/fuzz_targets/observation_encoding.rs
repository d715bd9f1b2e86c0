//! Observation encoding: for any two ticks that pass validation (the
//! previous and the current tick of one episode), the features the model
//! sees are finite, and the deterministic defensive posture and hold give
//! finite actions within the USV limits.
#![no_main]

use libfuzzer_sys::fuzz_target;
use prost::Message;
use proto::policy::v1 as pb;
use wire::Limits;
use wire::convert::tick_from_request;

fuzz_target!(|data: &[u8]| {
    // Two length-delimited requests: the previous tick, then the current one.
    let mut buf = data;
    let Ok(prev) = pb::ActRequest::decode_length_delimited(&mut buf) else {
        return;
    };
    let Ok(cur) = pb::ActRequest::decode_length_delimited(&mut buf) else {
        return;
    };
    let cfg = Limits::default();
    let (Ok(prev), Ok(cur)) = (
        tick_from_request(&prev, &cfg),
        tick_from_request(&cur, &cfg),
    ) else {
        return;
    };
    let mut encoder = policy::encoding::TickEncoder::new(&policy::config::TacticsConfig::default());
    encoder.encode(&prev);
    let f = encoder.encode(&cur);
    assert_eq!(f.escorts.len(), cur.escorts.len());
    assert_eq!(f.adversary.len(), cur.attackers.len());
    let finite = |xs: &[f32]| xs.iter().all(|x| x.is_finite());
    for row in &f.adversary {
        assert!(finite(row), "adversary features {row:?}");
    }
    for e in &f.escorts {
        assert!(finite(&e.ego), "ego {:?}", e.ego);
        assert!(e.radar.iter().all(|r| finite(r)));
        assert!(e.optical.iter().all(|r| finite(r)));
        assert!(e.friendly.iter().all(|r| finite(r)));
    }
    let limits = |a: &domain::Action| {
        a.thrust.is_finite()
            && a.rudder.is_finite()
            && a.thrust.abs() <= 1.0
            && a.rudder.abs() <= 1.0
    };
    assert!(service::defense::ring_actions(&cur).iter().all(limits));
    let mut posture = service::defense::Posture::new(&Default::default());
    assert!(posture.actions(&prev).iter().all(limits));
    assert!(posture.actions(&cur).iter().all(limits));
    let anchors: Vec<_> = prev.escorts.iter().map(|e| e.nav.position).collect();
    assert!(service::defense::hold_actions(&cur, &anchors)
        .iter()
        .all(limits));
});
