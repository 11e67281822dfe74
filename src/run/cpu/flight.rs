//! One rollout as a value that steps: its state, environment, accumulators and trace, one
//! [`Flight::advance`] a step. [`super::simulate`] runs a flight to its end; splitting
//! (`run::estimate::ams`) watches a flight's running metrics after every step and restarts
//! rollouts with a fresh link stream from a chosen step. The plain step of [`super::step`]
//! (with the run's world, [`super::step_world`]), nothing else.

use crate::data::records::{Backend, RolloutResult, Status, Trace};
use crate::model::plan::{Model, Plan, RolloutEnv, Start};
use crate::model::step::metrics::{RolloutAcc, observe};
use crate::model::step::world::WorldState;
use crate::model::step::{Real, Terms, UavState, states_in_range, to_precision};
use crate::run::record::{Outcome, finish, sample};

/// One rollout in flight.
#[derive(Clone, Debug)]
pub struct Flight<'a, R: Real> {
    plan: &'a Plan,
    model: &'a Model<R>,
    point: u32,
    rollout: u32,
    start: Start,
    /// Its obstacles and link model; the link key may be changed between steps.
    pub env: RolloutEnv<R>,
    s: Vec<UavState<R>>,
    terms: Vec<Terms<R>>,
    effort: Vec<R>,
    /// Its past states and held messages, when the run has a world (docs/model.md §11).
    world: Option<WorldState<R>>,
    /// Its accumulators after the last step.
    pub acc: RolloutAcc<R>,
    trace: Option<Trace>,
    /// The last step taken (0: only the start observed).
    pub k: u64,
    /// `Ok` until a state leaves the finite range.
    pub status: Status,
    /// The steps it will take: the horizon, or 0 for a start outside the finite range or one no
    /// draw made feasible.
    steps: u64,
}

impl<'a, R: Real> Flight<'a, R> {
    /// Rollout `rollout` of point `point` at t = 0, its start observed (and sampled when traced).
    pub fn new(plan: &'a Plan, model: &'a Model<R>, point: u32, rollout: u32) -> Self {
        let n = plan.n;
        let start = plan.start(point, rollout);
        let s = to_precision::<R>(&start.states);
        let env = plan.env_of::<R>(point, rollout, &start.obstacles);
        let effort = vec![R::zero(); n];
        let mut acc = RolloutAcc::new(n, env.obstacles.len());
        let mut trace = (rollout < plan.config.output.trace_rollouts).then(Trace::default);
        observe(
            &mut acc,
            &model.params,
            &model.graph,
            &env.obstacles,
            &plan.windows,
            0,
            R::zero(),
            &s,
            &effort,
        );
        if let Some(tr) = trace.as_mut() {
            sample(tr, plan, point, rollout, 0.0, &s, acc.fe_last.f64());
        }
        // A start outside the finite range, or one no draw made feasible, does not step.
        let status = if states_in_range(&s) {
            Status::Ok
        } else {
            Status::Nonfinite
        };
        let steps = if status == Status::Ok && start.feasible {
            plan.steps
        } else {
            0
        };
        let world = model.world.as_ref().map(|w| {
            WorldState::new(
                w,
                env.world.as_ref().expect("a world's draws"),
                &s,
                model.graph.src.len(),
            )
        });
        Self {
            plan,
            model,
            point,
            rollout,
            start,
            env,
            world,
            s,
            terms: vec![Terms::default(); n],
            effort,
            acc,
            trace,
            k: 0,
            status,
            steps,
        }
    }

    /// Whether it has taken its last step (the horizon, or non-finite).
    pub fn done(&self) -> bool {
        self.status != Status::Ok || self.k >= self.steps
    }

    /// Takes the next step and observes it; false when it was already done. A step that leaves
    /// the finite range ends the flight there, unobserved.
    pub fn advance(&mut self) -> bool {
        if self.done() {
            return false;
        }
        let k = self.k + 1;
        let dt = self.plan.config.run.dt_s;
        match self.world.as_mut() {
            None => super::step(
                self.model,
                &self.env,
                k,
                dt,
                &mut self.s,
                &mut self.terms,
                &mut self.effort,
            ),
            Some(ws) => {
                super::step_world(
                    self.model,
                    &self.env,
                    ws,
                    k,
                    dt,
                    &mut self.s,
                    &mut self.terms,
                    &mut self.effort,
                );
                ws.push(k, &self.s);
            }
        }
        if !states_in_range(&self.s) {
            self.status = Status::Nonfinite;
            return true;
        }
        self.k = k;
        let t = k as f64 * dt;
        observe(
            &mut self.acc,
            &self.model.params,
            &self.model.graph,
            &self.env.obstacles,
            &self.plan.windows,
            k,
            R::of(t),
            &self.s,
            &self.effort,
        );
        let every = u64::from(self.plan.config.output.trace_every_steps);
        if let Some(tr) = self.trace.as_mut()
            && k.is_multiple_of(every)
        {
            sample(
                tr,
                self.plan,
                self.point,
                self.rollout,
                t,
                &self.s,
                self.acc.fe_last.f64(),
            );
        }
        true
    }

    /// Its records (the row of rollout `rollout`: a restarted flight may be written under
    /// another index than the one its start was drawn for).
    pub fn finish_as(self, rollout: u32) -> RolloutResult {
        finish(
            self.plan,
            self.point,
            rollout,
            Backend::Cpu,
            Outcome::of(&self.start, self.status, self.k),
            &self.acc,
            self.trace,
        )
    }

    /// Its records.
    pub fn finish(self) -> RolloutResult {
        let r = self.rollout;
        self.finish_as(r)
    }
}
