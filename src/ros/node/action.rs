//! The `~/compute_margin` action's goal bookkeeping (ros2-client's synchronous
//! `ActionServer` is a set of services and topics; the state machine is ours): goals by id,
//! their statuses, which goals a cancel request names (action_msgs/srv/CancelGoal's rules),
//! results kept for clients that ask for them late.

use std::collections::VecDeque;

use ros2_client::action::{CancelGoalRequest, GoalId, GoalInfo, GoalStatusEnum};
use ros2_client::action_msgs::{CancelGoalResponseEnum, GoalStatus, GoalStatusArray};
use ros2_client::builtin_interfaces::Time as RosTime;
use ros2_client::RmwRequestId;

use crate::ros::msgs::{decode_cdr, encode_cdr, ComputeMarginResult};

/// Finished goals kept (their status listed, their result served) after they end.
pub const KEPT: usize = 16;

pub struct GoalRecord {
    pub id: GoalId,
    pub accepted_ns: i64,
    pub status: GoalStatusEnum,
    pub result: Option<ComputeMarginResult>,
    /// Result requests that arrived before the result.
    pub waiting: Vec<RmwRequestId>,
}

fn terminal(s: GoalStatusEnum) -> bool {
    matches!(s, GoalStatusEnum::Succeeded | GoalStatusEnum::Canceled | GoalStatusEnum::Aborted)
}

#[derive(Default)]
pub struct Goals {
    list: VecDeque<GoalRecord>,
}

impl Goals {
    /// Record an accepted goal: executing, or ended at once with `result` (`Aborted`).
    pub fn add(&mut self, id: GoalId, accepted_ns: i64, status: GoalStatusEnum, result: Option<ComputeMarginResult>) {
        self.list.push_back(GoalRecord { id, accepted_ns, status, result, waiting: Vec::new() });
        while self.list.len() > KEPT && self.list.front().is_some_and(|g| terminal(g.status)) {
            self.list.pop_front();
        }
    }

    pub fn get_mut(&mut self, id: &GoalId) -> Option<&mut GoalRecord> {
        self.list.iter_mut().find(|g| g.id == *id)
    }

    /// End a goal with its result; returns the result requests waiting for it.
    pub fn finish(&mut self, id: &GoalId, status: GoalStatusEnum, result: ComputeMarginResult) -> Vec<RmwRequestId> {
        match self.get_mut(id) {
            Some(g) => {
                g.status = status;
                g.result = Some(result);
                std::mem::take(&mut g.waiting)
            }
            None => Vec::new(),
        }
    }

    /// The goals a cancel request names that can still be cancelled (now `Canceling`), or
    /// why none: action_msgs/srv/CancelGoal — a zero id and zero stamp name every goal, a
    /// zero id and a stamp those accepted at or before it, an id that goal (and with a stamp
    /// also those accepted at or before it).
    pub fn cancel(&mut self, info: &GoalInfo) -> Result<Vec<GoalInfo>, CancelGoalResponseEnum> {
        let (id, stamp) = (info.goal_id, info.stamp.to_nanos());
        let named = |g: &GoalRecord| (id == GoalId::ZERO && stamp == 0) || g.id == id || (stamp != 0 && g.accepted_ns <= stamp);
        let mut out = Vec::new();
        for g in self.list.iter_mut().filter(|g| named(g) && !terminal(g.status)) {
            g.status = GoalStatusEnum::Canceling;
            out.push(GoalInfo { goal_id: g.id, stamp: RosTime::from_nanos(g.accepted_ns) });
        }
        if !out.is_empty() {
            return Ok(out);
        }
        Err(match self.list.iter().find(|g| g.id == id) {
            _ if id == GoalId::ZERO => CancelGoalResponseEnum::Rejected,
            Some(_) => CancelGoalResponseEnum::GoalTerminated,
            None => CancelGoalResponseEnum::UnknownGoal,
        })
    }

    pub fn status_array(&self) -> GoalStatusArray {
        GoalStatusArray { status_list: self.list.iter().map(|g| GoalStatus { goal_info: GoalInfo { goal_id: g.id, stamp: RosTime::from_nanos(g.accepted_ns) }, status: g.status }).collect() }
    }
}

/// The goal id and stamp of a cancel request. ros2-client 0.12 keeps
/// `CancelGoalRequest::goal_info` crate-private (its own async server reads it), so it is
/// read back through its CDR encoding, which is the message's wire form either way.
pub fn cancel_goal_info(req: &CancelGoalRequest) -> Result<GoalInfo, String> {
    #[derive(serde::Deserialize)]
    struct Fields {
        goal_info: GoalInfo,
    }
    decode_cdr::<Fields>(&encode_cdr(req)?).map(|f| f.goal_info)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(k: u8) -> GoalId {
        decode_cdr(&encode_cdr(&[k; 16]).unwrap()).unwrap()
    }

    fn info(goal: GoalId, stamp_ns: i64) -> GoalInfo {
        GoalInfo { goal_id: goal, stamp: RosTime::from_nanos(stamp_ns) }
    }

    /// CancelGoal's rules: an id names its goal, a stamp the goals accepted at or before it,
    /// zero and zero every goal; only goals not yet ended are cancelled; otherwise the
    /// reason (unknown id, already ended, nothing to cancel).
    #[test]
    fn a_cancel_request_names_goals_by_id_and_stamp() {
        let mut g = Goals::default();
        g.add(id(1), 100, GoalStatusEnum::Executing, None);
        g.add(id(2), 200, GoalStatusEnum::Aborted, Some(ComputeMarginResult::default()));
        g.add(id(3), 300, GoalStatusEnum::Executing, None);
        assert_eq!(g.cancel(&info(id(9), 0)).err(), Some(CancelGoalResponseEnum::UnknownGoal));
        assert_eq!(g.cancel(&info(id(2), 0)).err(), Some(CancelGoalResponseEnum::GoalTerminated));
        let c = g.cancel(&info(GoalId::ZERO, 150)).unwrap();
        assert_eq!(c.iter().map(|i| i.goal_id).collect::<Vec<_>>(), vec![id(1)]);
        assert_eq!(c[0].stamp.to_nanos(), 100);
        let c = g.cancel(&info(id(3), 0)).unwrap();
        assert_eq!(c.iter().map(|i| i.goal_id).collect::<Vec<_>>(), vec![id(3)]);
        let st: Vec<_> = g.status_array().status_list.iter().map(|s| s.status).collect();
        assert_eq!(st, vec![GoalStatusEnum::Canceling, GoalStatusEnum::Aborted, GoalStatusEnum::Canceling]);
        // Canceling goals are not terminal: cancelling all names them again.
        assert_eq!(g.cancel(&info(GoalId::ZERO, 0)).map(|c| c.len()), Ok(2));
        g.finish(&id(1), GoalStatusEnum::Canceled, ComputeMarginResult::default());
        g.finish(&id(3), GoalStatusEnum::Canceled, ComputeMarginResult::default());
        assert_eq!(g.cancel(&info(GoalId::ZERO, 0)).err(), Some(CancelGoalResponseEnum::Rejected));
    }

    /// A result request that arrives first waits for the result; finished goals beyond
    /// [`KEPT`] are forgotten oldest first.
    #[test]
    fn results_wait_for_their_goal_and_old_goals_are_forgotten() {
        let mut g = Goals::default();
        g.add(id(1), 1, GoalStatusEnum::Executing, None);
        let req = RmwRequestId { writer_gid: Default::default(), sequence_number: 7 };
        g.get_mut(&id(1)).unwrap().waiting.push(req);
        let r = ComputeMarginResult { success: true, ..Default::default() };
        assert_eq!(g.finish(&id(1), GoalStatusEnum::Succeeded, r.clone()).len(), 1);
        assert_eq!(g.get_mut(&id(1)).unwrap().result.as_ref(), Some(&r));
        for k in 2..=(KEPT as u8 + 1) {
            g.add(id(k), k as i64, GoalStatusEnum::Aborted, Some(ComputeMarginResult::default()));
        }
        assert!(g.get_mut(&id(1)).is_none() && g.get_mut(&id(2)).is_some());
        assert_eq!(g.status_array().status_list.len(), KEPT);
    }

    /// The cancel request's goal info survives the CDR round trip.
    #[test]
    fn a_cancel_requests_goal_info_is_read() {
        let want = info(id(5), 1_234_000_000_007);
        let bytes = encode_cdr(&(want.goal_id, want.stamp)).unwrap();
        let req: CancelGoalRequest = decode_cdr(&bytes).unwrap();
        let got = cancel_goal_info(&req).unwrap();
        assert_eq!((got.goal_id, got.stamp), (want.goal_id, want.stamp));
    }
}
