//! What a compiled step kernel does per agent-step, counted (docs/gpu.md, "What a kernel does").
//!
//! The kernel's naga IR is rewritten so that every operation of interest also increments a
//! counter (in an invocation-private array, added atomically to a buffer of its own,
//! `@group(1) @binding(0)`, when the invocation returns), and the runner runs
//! the rewritten kernel on a real batch; the counts divided by the agent-steps taken are the
//! kernel's operations per agent-step as executed: loops taken as often as they run, branches as
//! they go, the specialization, the world and the obstacles as the run file has them. What is
//! counted is naga's IR, what every backend receives: a driver's compiler may then fold, fuse or
//! unroll (a private-array load at an index it can prove constant becomes a register), so the
//! counts bound what reaches the hardware from above and say where the memory traffic is.
//!
//! Counted, each under its own name:
//! - loads and stores by address space (`load storage`, `store private`, …; `function` is a WGSL
//!   `var` of the function, a register once a compiler has it in SSA form), atomics and barriers;
//! - arithmetic: binary operations on floats and on integers or booleans (a vector operation
//!   counts once), and every built-in function by name (`exp`, `sqrt`, `atan2`, `length`, …);
//! - calls of the shader's own functions (each inlined by every backend compiler we know).

use naga::{
    AddressSpace, AtomicFunction, Block, Expression, Function, Handle, Literal, Module, Scalar, ScalarKind,
    Span, Statement, TypeInner,
};

/// Counters a kernel may have (the buffer's size in words).
pub const MAX_COUNTERS: usize = 64;

/// The counters of an instrumented kernel, by name, in the order of their slots.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// Name of each slot.
    pub names: Vec<String>,
}

impl Counters {
    fn slot(&mut self, name: &str) -> u32 {
        if let Some(i) = self.names.iter().position(|n| n == name) {
            return i as u32;
        }
        self.names.push(name.to_string());
        (self.names.len() - 1) as u32
    }
}

/// Why a kernel could not be instrumented.
#[derive(Debug, thiserror::Error)]
pub enum OpsError {
    /// The WGSL did not parse.
    #[error("the step kernel does not parse: {0}")]
    Parse(String),
    /// naga rejected the module.
    #[error("the step kernel does not validate: {0}")]
    Invalid(String),
    /// More distinct operations than [`MAX_COUNTERS`].
    #[error("more than {MAX_COUNTERS} kinds of operation to count")]
    TooMany,
}

/// The module of WGSL `source` with a counter increment beside every operation of interest,
/// and the counters' names.
pub fn instrument(source: &str) -> Result<(Module, Counters), OpsError> {
    let mut module =
        naga::front::wgsl::parse_str(source).map_err(|e| OpsError::Parse(e.emit_to_string(source)))?;
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .map_err(|e| OpsError::Invalid(e.emit_to_string(source)))?;
    // The counters every invocation adds to (group 1, binding 0), and its private tally.
    let shared = counter_array(&mut module, TypeInner::Atomic(Scalar::U32));
    let counters_var = module.global_variables.append(
        naga::GlobalVariable {
            name: Some("fmc_op_counters".into()),
            space: AddressSpace::Storage {
                access: naga::StorageAccess::LOAD | naga::StorageAccess::STORE,
            },
            binding: Some(naga::ResourceBinding { group: 1, binding: 0 }),
            ty: shared,
            init: None,
            memory_decorations: Default::default(),
        },
        Span::UNDEFINED,
    );
    let plain = counter_array(&mut module, TypeInner::Scalar(Scalar::U32));
    let zero = module
        .global_expressions
        .append(Expression::ZeroValue(plain), Span::UNDEFINED);
    let local_var = module.global_variables.append(
        naga::GlobalVariable {
            name: Some("fmc_op_local".into()),
            space: AddressSpace::Private,
            binding: None,
            ty: plain,
            init: Some(zero),
            memory_decorations: Default::default(),
        },
        Span::UNDEFINED,
    );
    let vars = Vars {
        shared: counters_var,
        local: local_var,
    };
    let mut counters = Counters::default();
    let handles: Vec<Handle<Function>> = module.functions.iter().map(|(h, _)| h).collect();
    for h in handles {
        let fun_info = &info[h];
        let mut f = std::mem::take(&mut module.functions[h]);
        let ctx = Ctx {
            module: &module,
            function: &f,
            info: fun_info,
        };
        let plan = ctx.plan(&f.body, &mut counters)?;
        f.body = rewrite(std::mem::take(&mut f.body), plan, &mut f, vars, None);
        module.functions[h] = f;
    }
    for i in 0..module.entry_points.len() {
        let fun_info = info.get_entry_point(i);
        let mut f = std::mem::take(&mut module.entry_points[i].function);
        let ctx = Ctx {
            module: &module,
            function: &f,
            info: fun_info,
        };
        let plan = ctx.plan(&f.body, &mut counters)?;
        let used = counters.names.len() as u32;
        let mut body = rewrite(std::mem::take(&mut f.body), plan, &mut f, vars, Some(used));
        if !matches!(body.last(), Some(Statement::Return { .. })) {
            flush(&mut body, &mut f, vars, used);
        }
        f.body = body;
        module.entry_points[i].function = f;
    }
    if counters.names.len() > MAX_COUNTERS {
        return Err(OpsError::TooMany);
    }
    Ok((module, counters))
}

/// The type `array<element, MAX_COUNTERS>` of 4-byte elements, in `module`.
fn counter_array(module: &mut Module, element: TypeInner) -> Handle<naga::Type> {
    let base = module.types.insert(
        naga::Type {
            name: None,
            inner: element,
        },
        Span::UNDEFINED,
    );
    let size = std::num::NonZeroU32::new(MAX_COUNTERS as u32).expect("nonzero");
    module.types.insert(
        naga::Type {
            name: None,
            inner: TypeInner::Array {
                base,
                size: naga::ArraySize::Constant(size),
                stride: 4,
            },
        },
        Span::UNDEFINED,
    )
}

/// The counter slots to increment before and after each statement of a block, and the plans of
/// its nested blocks, in the order [`rewrite`] meets them.
struct Plan {
    before: Vec<Vec<u32>>,
    after: Vec<Vec<u32>>,
    nested: Vec<Vec<Plan>>,
}

struct Ctx<'a> {
    module: &'a Module,
    function: &'a Function,
    info: &'a naga::valid::FunctionInfo,
}

impl Ctx<'_> {
    /// The address space a pointer expression points into.
    fn space(&self, mut e: Handle<Expression>) -> &'static str {
        loop {
            match self.function.expressions[e] {
                Expression::Access { base, .. } | Expression::AccessIndex { base, .. } => e = base,
                Expression::GlobalVariable(g) => return space_name(self.module.global_variables[g].space),
                Expression::LocalVariable(_) => return "function",
                Expression::FunctionArgument(i) => {
                    let ty = self.function.arguments[i as usize].ty;
                    return match self.module.types[ty].inner {
                        TypeInner::Pointer { space, .. } | TypeInner::ValuePointer { space, .. } => {
                            space_name(space)
                        }
                        _ => "value",
                    };
                }
                _ => return "other",
            }
        }
    }

    fn is_float(&self, e: Handle<Expression>) -> bool {
        let inner = self.info[e].ty.inner_with(&self.module.types);
        inner.scalar_kind() == Some(ScalarKind::Float)
    }

    /// The counters of one expression's evaluation.
    fn expression(&self, e: Handle<Expression>, counters: &mut Counters, out: &mut Vec<u32>) {
        match self.function.expressions[e] {
            Expression::Load { pointer } => out.push(counters.slot(&format!("load {}", self.space(pointer)))),
            Expression::Binary { left, .. } => {
                let kind = if self.is_float(left) {
                    "float op"
                } else {
                    "int/bool op"
                };
                out.push(counters.slot(kind));
            }
            Expression::Math { fun, .. } => out.push(counters.slot(&math_name(fun))),
            _ => {}
        }
    }

    fn plan(&self, block: &Block, counters: &mut Counters) -> Result<Plan, OpsError> {
        let mut plan = Plan {
            before: Vec::new(),
            after: Vec::new(),
            nested: Vec::new(),
        };
        for s in block.iter() {
            let mut before = Vec::new();
            let mut after = Vec::new();
            let mut nested = Vec::new();
            match s {
                Statement::Emit(range) => {
                    for e in range.clone() {
                        self.expression(e, counters, &mut after);
                    }
                }
                Statement::Store { pointer, .. } => {
                    before.push(counters.slot(&format!("store {}", self.space(*pointer))));
                }
                Statement::Atomic { pointer, .. } => {
                    before.push(counters.slot(&format!("atomic {}", self.space(*pointer))));
                }
                Statement::ControlBarrier(b) | Statement::MemoryBarrier(b) => {
                    let name = if b.contains(naga::Barrier::STORAGE) {
                        "barrier storage"
                    } else {
                        "barrier workgroup"
                    };
                    before.push(counters.slot(name));
                }
                Statement::WorkGroupUniformLoad { .. } => {
                    before.push(counters.slot("load workgroup"));
                    before.push(counters.slot("barrier workgroup"));
                }
                Statement::Call { .. } => before.push(counters.slot("call")),
                Statement::SubgroupCollectiveOperation { .. }
                | Statement::SubgroupBallot { .. }
                | Statement::SubgroupGather { .. } => before.push(counters.slot("subgroup op")),
                Statement::Block(b) => nested.push(self.plan(b, counters)?),
                Statement::If { accept, reject, .. } => {
                    nested.push(self.plan(accept, counters)?);
                    nested.push(self.plan(reject, counters)?);
                }
                Statement::Loop { body, continuing, .. } => {
                    nested.push(self.plan(body, counters)?);
                    nested.push(self.plan(continuing, counters)?);
                }
                Statement::Switch { cases, .. } => {
                    for c in cases {
                        nested.push(self.plan(&c.body, counters)?);
                    }
                }
                _ => {}
            }
            plan.before.push(before);
            plan.after.push(after);
            plan.nested.push(nested);
        }
        if counters.names.len() > MAX_COUNTERS {
            return Err(OpsError::TooMany);
        }
        Ok(plan)
    }
}

/// The counters: the buffer every invocation adds to, and its private tally.
#[derive(Clone, Copy)]
struct Vars {
    shared: Handle<naga::GlobalVariable>,
    local: Handle<naga::GlobalVariable>,
}

/// `block` with the increments of `plan` in place; in an entry point (`flush`: the counters in
/// use), the private tally added to the buffer before every return.
fn rewrite(block: Block, plan: Plan, f: &mut Function, counters: Vars, flush_slots: Option<u32>) -> Block {
    let mut out = Block::new();
    let Plan {
        before,
        after,
        nested,
    } = plan;
    for ((((mut s, span), before), after), nested) in
        block.span_into_iter().zip(before).zip(after).zip(nested)
    {
        for slot in before {
            increment(&mut out, f, counters, slot);
        }
        let mut nested = nested.into_iter();
        let mut next = |b: &mut Block, f: &mut Function| {
            let p = nested.next().expect("a plan per nested block");
            *b = rewrite(std::mem::take(b), p, f, counters, flush_slots);
        };
        match &mut s {
            Statement::Block(b) => next(b, f),
            Statement::If { accept, reject, .. } => {
                next(accept, f);
                next(reject, f);
            }
            Statement::Loop { body, continuing, .. } => {
                next(body, f);
                next(continuing, f);
            }
            Statement::Switch { cases, .. } => {
                for c in cases.iter_mut() {
                    next(&mut c.body, f);
                }
            }
            _ => {}
        }
        // A statement that leaves the block: its counts go first.
        let leaves = matches!(
            s,
            Statement::Return { .. } | Statement::Break | Statement::Continue | Statement::Kill
        );
        if leaves {
            for &slot in &after {
                increment(&mut out, f, counters, slot);
            }
            if let (Statement::Return { .. }, Some(used)) = (&s, flush_slots) {
                flush(&mut out, f, counters, used);
            }
            out.push(s, span);
        } else {
            out.push(s, span);
            for slot in after {
                increment(&mut out, f, counters, slot);
            }
        }
    }
    out
}

/// A pointer to element `slot` of counter array `var` (to be emitted: the last expression
/// appended).
fn element(f: &mut Function, var: Handle<naga::GlobalVariable>, slot: u32) -> Handle<Expression> {
    let base = f
        .expressions
        .append(Expression::GlobalVariable(var), Span::UNDEFINED);
    f.expressions
        .append(Expression::AccessIndex { base, index: slot }, Span::UNDEFINED)
}

/// `fmc_op_local[slot] += 1u` at the end of `out`.
fn increment(out: &mut Block, f: &mut Function, counters: Vars, slot: u32) {
    let pointer = element(f, counters.local, slot);
    let old = f
        .expressions
        .append(Expression::Load { pointer }, Span::UNDEFINED);
    let one = f
        .expressions
        .append(Expression::Literal(Literal::U32(1)), Span::UNDEFINED);
    let new = f.expressions.append(
        Expression::Binary {
            op: naga::BinaryOperator::Add,
            left: old,
            right: one,
        },
        Span::UNDEFINED,
    );
    // `one` needs no emitting, but a range may not skip it: two ranges.
    out.push(
        Statement::Emit(naga::Range::new_from_bounds(pointer, old)),
        Span::UNDEFINED,
    );
    out.push(
        Statement::Emit(naga::Range::new_from_bounds(new, new)),
        Span::UNDEFINED,
    );
    out.push(Statement::Store { pointer, value: new }, Span::UNDEFINED);
}

/// `atomicAdd(&fmc_op_counters[k], fmc_op_local[k])` for each counter in use, at the end of `out`.
fn flush(out: &mut Block, f: &mut Function, counters: Vars, used: u32) {
    for slot in 0..used {
        let from = element(f, counters.local, slot);
        let value = f
            .expressions
            .append(Expression::Load { pointer: from }, Span::UNDEFINED);
        let pointer = element(f, counters.shared, slot);
        out.push(
            Statement::Emit(naga::Range::new_from_bounds(from, value)),
            Span::UNDEFINED,
        );
        out.push(
            Statement::Emit(naga::Range::new_from_bounds(pointer, pointer)),
            Span::UNDEFINED,
        );
        out.push(
            Statement::Atomic {
                pointer,
                fun: AtomicFunction::Add,
                value,
                result: None,
            },
            Span::UNDEFINED,
        );
    }
}

fn space_name(space: AddressSpace) -> &'static str {
    match space {
        AddressSpace::Function => "function",
        AddressSpace::Private => "private",
        AddressSpace::WorkGroup => "workgroup",
        AddressSpace::Uniform => "uniform",
        AddressSpace::Storage { .. } => "storage",
        _ => "other",
    }
}

fn math_name(fun: naga::MathFunction) -> String {
    let debug = format!("{fun:?}");
    // Debug names are CamelCase (InverseSqrt): WGSL's are lower camel (inverseSqrt).
    let mut chars = debug.chars();
    match chars.next() {
        Some(c) => c.to_lowercase().chain(chars).collect(),
        None => debug,
    }
}
